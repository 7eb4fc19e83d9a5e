"""A smoke run of `jaxnmpc bench` and its timing helper."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import cli
from jaxnmpc.bench.timing import executable, timed


def test_timed_compiles_apart_and_returns_the_result():
    f = jax.jit(lambda x: jnp.sin(x) * 2)
    x = jnp.arange(3.0)
    compile_s, run_s, out = timed(f, x, repeats=3, number=2)
    assert compile_s > 0 and run_s > 0
    np.testing.assert_allclose(out, np.sin(np.arange(3.0)) * 2)
    c, exe = executable(f, x)
    assert c > 0
    assert timed(exe, x)[0] == 0.0  # an executable has nothing left to compile


@pytest.mark.slow
def test_bench_quick_smoke(tmp_path):
    """The whole `jaxnmpc bench --quick` (2-3 minutes: every peer built and solved, five
    jaxnmpc programs compiled): `-m slow`. Its pieces run by default: the timing helper here,
    the CasADi model and IPOPT in test_casadi_reference.py."""
    code = cli.main(["bench", "--quick", "--problems", "3", "--batches", "1,2", "--sections",
                     "compare,predictor", "--out", str(tmp_path)])
    assert code == 0
    res = json.loads((tmp_path / "results" / "solvers.json").read_text())
    s = res["closed_loop"]["summary"]
    assert {f"{k}/{start}" for k in ("jaxnmpc", "jaxnmpc_rti", "slsqp", "ipopt", "sqp_qpoases",
                                     "sqp_qrqp") for start in ("cold", "warm")} <= set(s)
    assert set(res["random"]["summary"]) >= {"jaxnmpc/cold", "ipopt/cold"}
    for r in s.values():
        assert np.isfinite(r["median_s"]) and r["median_s"] > 0
    assert s["jaxnmpc/warm"]["max_violation"] <= 1e-3
    assert set(res["amortised"]) == {"2"}
    report = (tmp_path / "REPORT.md").read_text()
    assert "CasADi + IPOPT" in report and "Predictor update" in report and "acados" in report
    assert (tmp_path / "results" / "solvers.png").stat().st_size > 0
