"""A smoke run of `jaxnmpc bench`, of the device check script and of their timing helper."""

import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import cli, solver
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


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.slow
def test_the_device_check_runs_at_tiny_sizes(tmp_path):
    """benchmarks/bench_device.py --tiny, in a process of its own (float32 as a user's, not the
    suite's float64): every section prints and writes finite figures, and the float64 run on
    the default device (here the CPU) equals the CPU's. A whole-tool run (five programs
    compiled, 95 s alone here): `-m slow`; its pieces (the batched solve, the Monte-Carlo
    study, the forward-mode gradient, a run on a device of choice) are the default run's."""
    out = tmp_path / "device.json"
    run = subprocess.run([sys.executable, str(BENCHMARKS / "bench_device.py"), "--tiny",
                          "--json", str(out)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    figures = json.loads(out.read_text())
    assert figures["backend"] == jax.default_backend()
    assert [r["lane_share"] for r in figures["solve"]] == [solver.LANE_SHARE]
    rates = [r["us_per_problem"] for r in figures["solve"]]
    rates += [r["scenario_steps_per_s"] for r in figures["monte_carlo"]]
    assert all(math.isfinite(r) and r > 0 for r in rates), rates
    assert all(math.isfinite(figures["gradient"][k]) for k in ("dJ_dQ", "dJ_dR"))
    assert figures["peak_memory"]["GB"] > 0
    check = figures["device_equals_cpu"]
    assert check["equal"] and check["max_tip_difference_m"] == 0.0, check
    for line in ("solve B=", "monte-carlo B=", "gradient of a", "float64 monte-carlo"):
        assert line in run.stdout, line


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
    # the same problems without the box, the CasADi peers built for them
    spheres = res["spheres"]
    assert spheres["closed_loop_spheres"]["problems"] == res["closed_loop"]["problems"]
    assert {"jaxnmpc/warm", "ipopt/warm", "sqp_qrqp/warm"} <= set(
        spheres["closed_loop_spheres"]["summary"])
    assert spheres["closed_loop_spheres"]["summary"]["jaxnmpc/warm"]["max_violation"] <= 1e-3
    report = (tmp_path / "REPORT.md").read_text()
    assert "CasADi + IPOPT" in report and "Predictor update" in report and "acados" in report
    assert "without the box" in report
    assert (tmp_path / "results" / "solvers.png").stat().st_size > 0


def test_bench_without_acados_says_so_in_one_line(tmp_path, monkeypatch):
    """No acados environment: the acados section is one line and nothing else runs."""
    from jaxnmpc import bench
    from jaxnmpc.bench import acados

    monkeypatch.delenv(acados.PYTHON_VARIABLE, raising=False)
    monkeypatch.setattr(acados, "env_dir", lambda: tmp_path / "no-env")
    lines = []
    bench.run(tmp_path / "out", sections=("acados",), log=lines.append)
    assert sum("acados: not installed" in line for line in lines) == 1
    assert not any("compiled" in line for line in lines)  # no problem was even harvested
    assert (tmp_path / "out" / "REPORT.md").exists()


def test_acados_problems_are_the_sphere_only_ones():
    """What the acados worker is sent: the boxes masked out, one live sphere required."""
    from jaxnmpc.bench import acados
    from jaxnmpc.bench.problems import random_problems

    problems = random_problems(3)
    only = acados.sphere_only(problems)
    assert not np.any(np.asarray(only.obstacles.box_mask))
    assert np.all(np.asarray(problems.obstacles.box_mask))
    arrays = acados.export_problems({"random": only})
    assert arrays["random/x0"].shape == (3, 8) and arrays["random/spheres"].shape == (3, 5, 3)
    np.testing.assert_array_equal(arrays["random/spheres"],
                                  np.asarray(only.obstacles.spheres.center[:, :, 0]))
    two = only.obstacles.replace_stacked(
        spheres=only.obstacles.spheres.replace_stacked(
            center=jnp.concatenate([only.obstacles.spheres.center] * 2, axis=2),
            radius=jnp.concatenate([only.obstacles.spheres.radius] * 2, axis=-1)),
        sphere_mask=jnp.ones((3, 2), bool))
    with pytest.raises(ValueError, match="exactly one live sphere"):
        acados.export_problems({"random": acados.Problems(only.x0, only.desired, two)})


# read at collection, before the session's fixtures point the cache directory at a temporary one
ACADOS_PYTHON = __import__("jaxnmpc.bench.acados", fromlist=["python"]).python()


@pytest.mark.slow
@pytest.mark.skipif(ACADOS_PYTHON is None,
                    reason="no acados environment (jaxnmpc bench --install-acados)")
def test_acados_section_solves_and_is_judged(tmp_path):
    """The acados section end to end on 3 problems per set (two C builds, minutes)."""
    from jaxnmpc.bench import acados
    from jaxnmpc.bench.problems import f32, random_problems
    from jaxnmpc.nmpc import NMPCConfig

    problems = random_problems(3)
    out = acados.section(f32(NMPCConfig.paper()), {"closed_loop": problems, "random": problems},
                         (1, 2), ACADOS_PYTHON, log=lambda _: None)
    s = out["closed_loop"]["summary"]
    assert {"acados_sqp/cold", "acados_sqp/warm", "acados_rti/warm", "jaxnmpc/warm"} <= set(s)
    for key in ("acados_sqp/cold", "jaxnmpc/cold"):
        assert s[key]["median_s"] > 0 and s[key]["max_violation"] < np.inf
    assert out["peers"]["acados_sqp"]["build_s"] > 0
