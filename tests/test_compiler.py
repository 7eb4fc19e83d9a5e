"""The library's XLA options (`jaxnmpc.compiler`): chosen only where this jaxlib accepts them,
left to XLA where the user asks, and the same results as XLA's defaults."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import optimised

from jaxnmpc import compiler, dynamics, geometry, scenarios
from jaxnmpc.params import ArmParams


@pytest.fixture
def fresh(monkeypatch):
    """options() decided anew under this test's environment, and again after it."""
    compiler.accepted_options.cache_clear()
    yield monkeypatch
    compiler.accepted_options.cache_clear()


def _accepts(opts) -> bool:
    try:
        jax.jit(lambda x: x * 2, compiler_options=opts).lower(1.0).compile()
    except jax.errors.JaxRuntimeError:
        return False
    return True


def test_the_cpu_options_where_this_jaxlib_accepts_them(fresh):
    fresh.delenv(compiler.ENV, raising=False)
    fresh.delenv("XLA_FLAGS", raising=False)
    expected = compiler.CPU_OPTIONS if _accepts(compiler.CPU_OPTIONS) else {}
    assert jax.default_backend() == "cpu"
    first = compiler.options()
    assert first == expected
    first["xla_cpu_use_fusion_emitters"] = True  # a copy: the next caller's are unchanged
    assert compiler.options() == expected


def test_no_cpu_option_on_another_backend(fresh):
    """On a GPU or TPU the CPU's options are never passed (XLA refuses unknown options)."""
    fresh.delenv(compiler.ENV, raising=False)
    fresh.delenv("XLA_FLAGS", raising=False)
    fresh.setattr(jax, "default_backend", lambda: "gpu")
    assert compiler.options() == {}


def test_an_option_this_jaxlib_does_not_know_is_left_out(fresh):
    fresh.setattr(compiler, "CPU_OPTIONS", {"xla_cpu_no_such_option": False})
    assert compiler.options() == {}
    assert float(compiler.jit(lambda x: x + 1)(1.0)) == 2.0


@pytest.mark.parametrize("env", [{compiler.ENV: "1"},
                                 {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}])
def test_the_user_can_keep_xlas_defaults(fresh, env):
    for name, value in env.items():
        fresh.setenv(name, value)
    assert compiler.options() == {}


def test_the_options_change_the_machine_code_not_the_arithmetic():
    """float64: a 10-s rollout of the arm and its clearance from the paper's box, compiled with
    the options, with XLA's defaults and optimised, agree to rounding."""
    params = ArmParams.paper()
    x0 = jnp.asarray([0.1, 0.4, -1.2, 0.3, 0.0, 0.0, 0.0, 0.0])
    V = jnp.asarray(np.random.default_rng(0).uniform(-24, 24, (20, 4)))
    obstacles = scenarios.rectangle().obstacles.at(0)

    def run(x0, V):
        xs = dynamics.rollout(params, x0, V, 0.5, 4)
        return xs, jax.vmap(geometry.clearance, (None, 0, None))(params, xs[:, :4], obstacles)

    # the references with XLA's own emitters and at its default optimisation level
    # (tests/conftest.py compiles the suite unoptimised, with the library's option in XLA_FLAGS)
    ours = compiler.jit(run)(x0, V)
    default = jax.jit(run, compiler_options={"xla_cpu_use_fusion_emitters": True})(x0, V)
    assert ours[0].dtype == jnp.float64
    assert np.all(np.isfinite(default[0]))
    for ref in (default, optimised(run)(x0, V)):
        for a, b in zip(ours, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
