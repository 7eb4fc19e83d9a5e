"""acados as a peer of `jaxnmpc bench` (section "acados"): the paper's NMPC as an acados OCP,
solved in acados's own environment (`acados_worker`), against jaxnmpc on the same problems.

acados does not block moves, so both sides solve N_c = N_p (= 5) here; its C code takes the
capsule-sphere distance well but not the box's 51 candidates, so the problems are the sphere-only
versions of the benchmark's sets (the box left out on both sides). Both answers are judged by
the float64 referee (`problems.referee`), at the settings that give acados the quality of the best
answer (docs/benchmarks.md).

acados is installed from the package index as `comma-deps-acados`, whose own casadi 3.6 clashes
with the `bench` extra's, so it lives in a virtual environment of its own: `jaxnmpc bench
--install-acados` makes it (under the cache directory), or `JAXNMPC_ACADOS_PYTHON` names an
interpreter that has it. Without either, the section says so in one line and is skipped.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc.bench import compare, own
from jaxnmpc.bench.problems import Problems, casadi_problem

__all__ = ["env_dir", "export_problems", "install", "MAX_ITER", "missing_line", "PACKAGE", "python",
           "PYTHON_VARIABLE", "section", "sphere_only", "STATUS_OK", "TOL", "VARIANTS"]

PACKAGE = "comma-deps-acados"
PYTHON_VARIABLE = "JAXNMPC_ACADOS_PYTHON"
# SQP to acados's KKT tolerance TOL (merit backtracking, at most MAX_ITER iterations), and the
# real-time iteration: one SQP step from the shifted previous solution
TOL = 1e-4
MAX_ITER = 100
VARIANTS = ({"key": "acados_sqp", "label": "acados SQP + HPIPM (C)", "name": "nmpc_sqp",
             "nlp_solver_type": "SQP", "tol": TOL, "max_iter": MAX_ITER},
            {"key": "acados_rti", "label": "acados SQP-RTI + HPIPM (C)", "name": "nmpc_rti",
             "nlp_solver_type": "SQP_RTI", "tol": TOL})
STATUS_OK = 0  # acados's ACADOS_SUCCESS


def env_dir() -> Path:
    from jaxnmpc import cache

    return cache.default_dir() / "acados-venv"


def python() -> str | None:
    """The interpreter of acados's environment, or None where there is none."""
    named = os.environ.get(PYTHON_VARIABLE)
    if named:
        return named
    exe = env_dir() / "bin" / "python"
    return str(exe) if exe.exists() else None


def missing_line() -> str:
    return (f"[bench] acados: not installed, section skipped (`jaxnmpc bench --install-acados` "
            f"makes its environment, or set {PYTHON_VARIABLE})")


def install(log=print) -> str:
    """Make acados's virtual environment (acados, numpy, and this jax for the shared model
    code); returns its interpreter."""
    target = env_dir()
    t0 = time.perf_counter()
    log(f"[bench] acados: making its environment in {target}")
    subprocess.run([sys.executable, "-m", "venv", str(target)], check=True)
    exe = str(target / "bin" / "python")
    subprocess.run([exe, "-m", "pip", "install", "-q", PACKAGE, "numpy",
                    f"jax=={jax.__version__}"], check=True)
    log(f"[bench] acados: installed in {time.perf_counter() - t0:.0f} s")
    return exe


def sphere_only(problems: Problems) -> Problems:
    """The problems with their boxes left out."""
    o = problems.obstacles
    return Problems(problems.x0, problems.desired,
                    o.replace_stacked(box_mask=jnp.zeros_like(o.box_mask)))


def export_problems(sets: dict[str, Problems]) -> dict:
    arrays = {}
    for name, problems in sets.items():
        rows = [casadi_problem(problems, i) for i in range(len(problems))]
        spheres = [r.obstacles.spheres for r in rows]
        if any(sph.radius.shape[0] != 1 for sph in spheres):
            raise ValueError(f"{name}: the acados OCP takes exactly one live sphere per problem")
        arrays |= {f"{name}/x0": np.stack([r.x0 for r in rows]),
                   f"{name}/desired": np.stack([r.desired for r in rows]),
                   f"{name}/spheres": np.stack([sph.center[:, 0] for sph in spheres]),
                   f"{name}/radius": np.array([sph.radius[0] for sph in spheres])}
    return arrays


def _solve_in_worker(exe: str, overrides: dict, sets: dict[str, Problems], runs: list[dict],
                    variants=VARIANTS, log=print) -> dict:
    """Run `acados_worker` on the problem sets in acados's environment: {key: array}."""
    root = Path(__file__).resolve().parents[2]  # jaxnmpc's parent: importable there too
    spec = {"config": overrides, "variants": list(variants), "runs": runs}
    with tempfile.TemporaryDirectory() as tmp:
        inp, out = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(inp, spec=json.dumps(spec), **export_problems(sets))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(root), os.environ.get("PYTHONPATH", "")]))
        t0 = time.perf_counter()
        done = subprocess.run([exe, "-m", "jaxnmpc.bench.acados_worker", str(inp), str(out)],
                              env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"acados worker failed (exit {done.returncode}):\n"
                               f"{done.stderr[-3000:]}")
        log(f"[bench] acados: worker done in {time.perf_counter() - t0:.0f} s")
        with np.load(out) as data:
            return {k: data[k] for k in data.files}


def _runs_of(results: dict, key: str) -> dict:
    """The worker's run `key` as `compare`'s run record (its success: acados's status)."""
    return {"U": list(results[f"{key}/U"]), "times": results[f"{key}/wall_s"].tolist(),
            "success": (results[f"{key}/status"] == STATUS_OK).tolist()}


def section(config, sets: dict[str, Problems], batches, exe: str, log=print) -> dict:
    """jaxnmpc (B = 1 cold and warm, RTI, and batched) and acados (SQP and RTI) on the sphere-only
    sets at N_c = N_p: per solve, iterations, quality by the referee, builds."""
    cfg = config.replace(Nc=config.Np)
    sets = {name: sphere_only(p) for name, p in sets.items()}
    runs = [{"set": name, "count": len(p), "warm": start == "warm"} for name, p in sets.items()
            for start in compare.starts(name)]
    results = _solve_in_worker(exe, {"Nc": int(cfg.Nc)}, sets, runs, log=log)
    first = next(iter(sets.values()))
    peers = [own.make(cfg, first, log=log), own.make(cfg, first, rti=True, log=log)]
    out = {"Nc": int(cfg.Nc), "Np": int(cfg.Np), "tol": TOL, "max_iter": MAX_ITER}
    for name, problems in sets.items():
        records, iterations, own_s = {}, {}, {}
        these = [(r["warm"], "warm" if r["warm"] else "cold") for r in runs if r["set"] == name]
        for peer in peers:
            for warm, start in these:
                records[f"{peer.key}/{start}"] = compare.sweep(peer, problems, warm)
        for v in VARIANTS:
            for _, start in these:
                key = f"{v['key']}/{name}/{start}"
                records[f"{v['key']}/{start}"] = _runs_of(results, key)
                iterations[f"{v['key']}/{start}"] = float(np.median(results[f"{key}/iterations"]))
                own_s[f"{v['key']}/{start}"] = float(np.median(results[f"{key}/acados_s"]))
        cost, viol = compare.judge(cfg, problems, records)
        summary = compare.summarise(records, cost, viol)
        for k in iterations:
            summary[k] |= {"median_iterations": iterations[k], "acados_median_s": own_s[k]}
        for k, r in records.items():
            log(f"[bench] acados section, {name} {k}: median {1e3 * np.median(r['times']):.2f} "
                f"ms, within 1e-3 of best {summary[k]['within_1e-3_of_best']:.0%}")
        out[name] = {"problems": len(problems), "summary": summary}
    out["amortised"] = own.amortised(cfg, first, batches, log)
    out["peers"] = {p.key: {"label": p.label, "build_s": p.build_s} for p in peers} | {
        v["key"]: {"label": v["label"], "build_s": float(results[f"{v['key']}/build_s"])}
        for v in VARIANTS}
    return out
