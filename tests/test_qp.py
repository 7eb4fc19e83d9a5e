"""The elastic box QP (jaxnmpc/qp.py) against SciPy's SLSQP on the same problem, written with
its elastic slacks as explicit variables."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so
from helpers import optimised

from jaxnmpc import compiler, qp

N, M = 8, 45  # the NMPC's sizes: 2 moves x 4 voltages, 5 steps x 9 constraints
solve = jax.jit(lambda *a: qp.solve(*a, iterations=12))  # also nested in x_of: no top-level options
solve_11 = compiler.jit(lambda *a: qp.solve(*a, iterations=11))


def problem(rng, feasible):
    A = rng.normal(size=(N, N))
    H = A @ A.T + 0.1 * np.eye(N)
    G = rng.normal(size=(M, N))
    h = rng.uniform(0.1, 1.0, M) if feasible else rng.uniform(-3.0, 1.0, M)
    return (H, 3 * rng.normal(size=N), G, h, -rng.uniform(0.5, 2, N), rng.uniform(0.5, 2, N),
            np.full(M, 5.0))


def reference(H, g, G, h, lo, hi, nu):
    """min 1/2 x'Hx + g'x + nu't  s.t.  Gx - t <= h, t >= 0, lo <= x <= hi, by SLSQP."""
    def f(y):
        return 0.5 * y[:N] @ H @ y[:N] + g @ y[:N] + nu @ y[N:]

    r = so.minimize(f, np.concatenate([np.zeros(N), np.maximum(-h, 0) + 1]),
                    jac=lambda y: np.concatenate([H @ y[:N] + g, nu]), method="SLSQP",
                    bounds=list(zip(lo, hi, strict=True)) + [(0, None)] * M,
                    constraints=[{"type": "ineq", "fun": lambda y: h - G @ y[:N] + y[N:],
                                  "jac": lambda y: np.hstack([-G, np.eye(M)])}],
                    options={"maxiter": 500, "ftol": 1e-14})
    return r.fun


@pytest.mark.parametrize("feasible", [True, False])
def test_matches_slsqp_and_satisfies_kkt(feasible):
    rng = np.random.default_rng(int(feasible))
    for _ in range(8):
        H, g, G, h, lo, hi, nu = P = problem(rng, feasible)
        sol = solve(*P)
        x, z = np.asarray(sol.x), np.asarray(sol.z)
        ours = 0.5 * x @ H @ x + g @ x + nu @ np.maximum(G @ x - h, 0.0)
        ref = reference(*P)
        assert ours <= ref + 1e-6 * max(1.0, abs(ref))
        assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)
        assert np.all(z >= -1e-9) and np.all(z <= nu + 1e-6)
        # stationarity on the coordinates strictly inside the box
        inside = (x > lo + 1e-6) & (x < hi - 1e-6)
        np.testing.assert_allclose((H @ x + g + G.T @ z)[inside], 0.0, atol=1e-6)
        if feasible:  # the penalty exceeds the multipliers: the hard constraints hold
            assert np.all(G @ x <= h + 1e-7)


QP_FIELDS = ("H", "g", "G", "h", "lo", "hi", "nu")


def x_of(*args):
    """The replayed QP's minimiser at the solver's 12 iterations (`solve`)."""
    return solve(*args).x


# reverse mode and the value of ct . x, compiled once for the replayed QP's tests
_vjp = compiler.jit(lambda args, ct: jax.vjp(x_of, *args)[1](ct))
_value = compiler.jit(lambda args, ct: ct @ x_of(*args))


def replayed_qp() -> list:
    """The captured closed-loop QP of tests/data/qp_reverse_nan.npz, in `qp.solve`'s order."""
    data = np.load(Path(__file__).parent / "data" / "qp_reverse_nan.npz")
    return [jnp.asarray(data[k]) for k in QP_FIELDS]


def test_reverse_mode_is_finite_where_the_measure_reaches_float64s_resolution():
    """The first QP of a closed-loop solve (random scene 3 of `random_scenes(1, 8, 20.0)`, step
    16, float64) whose duality measure falls to 2e-17 by the 12th iteration: reverse mode
    through the iterations, compiled, was NaN there (eagerly, op by op, finite). The iterate is
    now held at `qp.HOLD_GAP`, its discarded step taken from a finite stand-in: the compiled
    derivative is finite and equals central differences along a random direction of each
    input. (Differences, not the op-by-op derivative: the same check in a third of the time.)"""
    args = replayed_qp()

    ct = jnp.ones(args[0].shape[0])
    compiled = _vjp(args, ct)

    def value(a):
        return _value(a, ct)

    # h = 1e-6: the iterations' rounding (~1e-13 in x) stays below 1e-6 of each difference
    h = 1e-6
    largest = max(float(np.max(np.abs(c))) for c in compiled)
    rng = np.random.default_rng(0)
    for i, (name, c) in enumerate(zip(QP_FIELDS, compiled, strict=True)):
        assert np.all(np.isfinite(c)), name
        v = rng.normal(size=args[i].shape)
        v = 0.5 * (v + v.T) if name == "H" else v
        plus, minus = list(args), list(args)
        plus[i], minus[i] = args[i] + h * v, args[i] - h * v
        fd = (float(value(plus)) - float(value(minus))) / (2 * h)
        np.testing.assert_allclose(float(np.sum(c * v)), fd, rtol=1e-3, atol=1e-6 * largest,
                                   err_msg=name)


def test_a_float32_qp_holds_at_float32s_resolution():
    """The same QP in float32: held at `qp.hold_gap(float32)` (the same ulps as float64's
    hold), its compiled reverse-mode derivative is finite (held at float64's 1e-15, it ran on
    to a measure of 2e-11 and was NaN), and its objective is above the float64 optimum by at
    most the held iterate's total complementarity, the interior point's own bound (measured:
    6.4e-6 against 9.5e-5)."""
    args64 = replayed_qp()
    args = [a.astype(jnp.float32) for a in args64]
    assert qp.hold_gap(jnp.float64) == qp.HOLD_GAP
    assert qp.hold_gap(jnp.float32) > 1e3 * qp.HOLD_GAP

    ct = jnp.ones(args[0].shape[0], jnp.float32)
    sol = solve(*args)
    assert float(sol.gap) <= qp.hold_gap(jnp.float32)  # held, not run to the end
    compiled = _vjp(args, ct)
    for name, c in zip(QP_FIELDS, compiled, strict=True):
        assert np.all(np.isfinite(c)), name
    H, g, G, h, lo, hi, nu = (np.asarray(a) for a in args64)

    def objective(x):
        return 0.5 * x @ H @ x + g @ x + nu @ np.maximum(G @ x - h, 0.0)

    x64 = np.asarray(solve(*args64).x)
    scale = 1.0 / max(np.max(np.abs(np.diag(H))), np.max(np.abs(g)))  # the solve's own
    bound = 2 * sum(G.shape) * float(sol.gap) / scale  # every pair's complementarity
    assert 0.0 <= objective(np.asarray(sol.x, float)) - objective(x64) <= bound


# two programs compared to the bit, so compiled as a user's are (unoptimised, the two loops'
# code may round differently)
fixed_12 = optimised(lambda *a: qp.solve(*a, iterations=12))
until_held = optimised(lambda *a: qp.solve(*a, iterations=12, stop_when_held=True))


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_stopping_when_held_gives_the_fixed_counts_solution(dtype):
    """A held iterate never changes again, so the loop that stops at the hold returns what the
    12 fixed iterations do, to the bit: on random feasible and infeasible problems and the
    replayed QP. Some are held within 11 iterations, so the early stop is exercised (measured:
    float64 2 of the 9, the replayed QP among them; float32 all 9, after 6-10 iterations)."""
    rng = np.random.default_rng(3)
    cases = [problem(rng, feasible) for feasible in (True, False) for _ in range(4)]
    cases.append(replayed_qp())
    held_early = 0
    for args in cases:
        args = [jnp.asarray(a, dtype) for a in args]
        fixed, early = fixed_12(*args), until_held(*args)
        for name, a, b in zip(qp.QPSolution._fields, fixed, early, strict=True):
            np.testing.assert_array_equal(a, b, err_msg=name)
        held_early += float(solve_11(*args).gap) <= qp.hold_gap(dtype)
    assert held_early >= 1


def test_reverse_mode_is_finite_with_a_zero_row():
    """A constraint that does not depend on x (a disabled clearance bound reads -1 whatever U
    is) gives G a zero row. Its normalisation took sqrt at 0, whose derivative is infinite:
    reverse mode through the QP was NaN. Now finite, and equal to central differences along
    random directions of g and of G's other rows (a perturbed zero row is normalised to unit
    length: no difference is smooth there)."""
    args = replayed_qp()
    args[2] = args[2].at[3].set(0.0)  # G
    args[3] = args[3].at[3].set(1.0)  # h: the row holds whatever x is
    ct = jnp.ones(args[0].shape[0])  # the derivative of sum(x)
    grads = _vjp(args, ct)
    for name, c in zip(QP_FIELDS, grads, strict=True):
        assert np.all(np.isfinite(c)), name
    dg, dG = grads[1], grads[2]

    def value(g, G):
        return float(_value([args[0], g, G, *args[3:]], ct))

    g, G = args[1], args[2]
    rng = np.random.default_rng(1)
    step = 1e-6
    for d, vg, vG in ((dg, rng.normal(size=g.shape), 0.0),
                      (dG, 0.0, rng.normal(size=G.shape) * (np.arange(G.shape[0]) != 3)[:, None])):
        up, down = value(g + step * vg, G + step * vG), value(g - step * vg, G - step * vG)
        fd = (up - down) / (2 * step)
        exact = float(np.sum(dg * vg) + np.sum(dG * vG))
        np.testing.assert_allclose(exact, fd, rtol=1e-4, atol=1e-6 * float(np.max(np.abs(d))))
