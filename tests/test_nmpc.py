"""The NMPC problem (jaxnmpc/nmpc.py): cost (5) computed by hand, the move horizon, and the
settings' validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import compiler, nmpc
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import random_problem as instance

P = ArmParams.paper()
_predict = compiler.jit(nmpc.predict)
_cost = compiler.jit(nmpc.cost)


def test_cost_is_eq5():
    config = nmpc.NMPCConfig.soft_only(dp_smoothing=0.0)
    x0, d, o = instance(1)
    U = jnp.full((2, 4), 3.0)
    pred = _predict(config, P, U, x0, d, o)
    dp = np.linalg.norm(np.asarray(pred.tip - d), axis=1)
    do = np.asarray(pred.do)
    expected = np.sum(1.0 * (np.exp(dp) - 1) / (np.exp(2.4) - 1)
                      + 0.1 * (np.exp(-do) - np.exp(-1.2)) / (1 - np.exp(-1.2)))
    np.testing.assert_allclose(_cost(config, P, U, x0, d, o), expected, rtol=1e-12)
    np.testing.assert_allclose(nmpc.moves(config, U), jnp.stack([U[0], U[1], U[1], U[1], U[1]]))


@pytest.mark.parametrize("kwargs,field", [(dict(Nc=6), "Nc"), (dict(Np=0), "Np"),
                                          (dict(T=0.0), "T"), (dict(Q=-1.0), "Q"),
                                          (dict(v_min=(30.0,) * 4), "v_min"),
                                          (dict(R=float("nan")), "R"),
                                          (dict(differentiation="fd"), "differentiation"),
                                          (dict(iterations=0), "iterations"),
                                          (dict(merit_penalty=0.0), "merit_penalty"),
                                          (dict(prediction_margin=-1.0), "prediction_margin"),
                                          (dict(margin_cap=float("nan")), "margin_cap")])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        nmpc.NMPCConfig.soft_only(**kwargs)


def test_the_sampling_period_is_static_and_never_traced():
    """The scene is sampled at its own period, so the model's must not be varied apart from it:
    T is no leaf (vmap, grad and sweeps cannot reach it), a traced value is refused by name, and
    a concrete one of any numeric type is kept as a Python float."""
    config = nmpc.NMPCConfig.paper(T=np.float32(0.25))
    assert type(config.T) is float and config.T == 0.25
    assert "T" in nmpc.STATIC and "T" not in nmpc.SCALARS
    assert len(jax.tree.leaves(config)) == len(jax.tree.leaves(config.replace(T=1.0)))
    assert jax.tree.structure(config) != jax.tree.structure(config.replace(T=1.0))
    with pytest.raises(ValueError, match=r"NMPCConfig\.T: .*cannot be traced"):
        jax.vmap(lambda T: nmpc.NMPCConfig.paper(T=T).Q)(jnp.array([0.25, 0.5]))
    with pytest.raises(ValueError, match=r"NMPCConfig\.T: .*cannot be traced"):
        jax.grad(lambda T: nmpc.NMPCConfig.paper().replace(T=T).Q)(0.5)


def test_the_self_motion_term_is_the_velocity_s_null_space_part():
    """`nmpc.self_motion` against the singular value decomposition of the tip's Jacobian: the
    damped projector keeps each row-space component of q' / h by lambda^2 / (sigma^2 + lambda^2)
    and the null-space component whole; so a velocity along the null space is kept (to 1e-9),
    one that only moves the tip is dropped but for its damped share, and the cost adds the
    term's weight times its squared norm over the predicted states."""
    config = nmpc.NMPCConfig.paper()
    x0, d, o = instance(2)
    U = jnp.full((2, 4), 3.0)
    pred = _predict(config, P, U, x0, d, o)
    half = 0.5 * (np.asarray(config.qd_max) - np.asarray(config.qd_min))
    lam = nmpc.SELF_MOTION_DAMPING
    r = np.asarray(nmpc.self_motion(config, pred, U))
    for j in range(config.Np):
        u, s, vt = np.linalg.svd(np.asarray(pred.jacobian[j]))  # (3, 4): vt[3] spans the null
        qd = np.asarray(pred.states[j, 4:]) / half
        shares = np.append(lam**2 / (s**2 + lam**2), 1.0)
        np.testing.assert_allclose(r[j], vt.T @ (shares * (vt @ qd)), atol=1e-12)
        null = pred._replace(states=pred.states.at[j, 4:].set(vt[3] * half))
        np.testing.assert_allclose(nmpc.self_motion(config, null, U)[j], vt[3], atol=1e-9)
        tip_only = pred._replace(states=pred.states.at[j, 4:].set(vt[0] * half))
        assert np.linalg.norm(nmpc.self_motion(config, tip_only, U)[j]) < 1e-2
    without = config.replace(self_motion_weight=0.0)
    np.testing.assert_allclose(
        nmpc.prediction_cost(config, pred, U) - nmpc.prediction_cost(without, pred, U),
        config.self_motion_weight * np.sum(r**2), rtol=1e-10)
