"""The plan of `jaxnmpc bench` (quick or full) and its run."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from jaxnmpc.bench import acados, casadi_sqp, compare, ipopt, loop, own, report, scaling, slsqp
from jaxnmpc.bench.machine import load, machine
from jaxnmpc.bench.problems import f32, random_problems
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.output import write_json

__all__ = ["FULL", "PEERS", "QUICK", "run", "SECTIONS", "SLOW"]

SECTIONS = ("compare", "acados", "loop", "throughput", "predictor", "growth", "scaleout")
PEERS = ("jaxnmpc", "jaxnmpc_rti", "slsqp", "ipopt", "sqp_qpoases", "sqp_qrqp", "sqp_c")
# The interpreted CasADi peers take 0.03-0.4 s per solve here (the exact Hessian of the
# expanded model, docs/benchmarks.md): they run on the first problems of each set only.
SLOW = {"ipopt": 20, "sqp_qpoases": 10, "sqp_qrqp": 10}
# quick: one batch size, few problems, the slow peers on a handful, the C build only when it is
# cached, and the sections that only recompile at other sizes left out (acados's two C builds
# take minutes: `--sections acados` runs them)
QUICK = dict(problems=20, random=10, batches=(1, 64), limits={k: 5 for k in SLOW},
             compiled_c="cached", loop_peers=(), loop_duration=60.0,
             windows=(25, 100), iterations=(2,), sections=("compare", "predictor"))
# full: within 15 minutes on this shared 2-core machine, so the sizes that only recompile
# (batches, windows, horizons) are few, and the scale-out (a subprocess compiling per device
# count) runs on request only (--sections scaleout)
FULL = dict(problems=200, random=200, batches=(1, 256, 1024), limits=SLOW,
            # the interpreted SQP is left out of the loop: the compiled one is the same solver
            compiled_c="build", loop_peers=("jaxnmpc", "jaxnmpc_rti", "slsqp", "ipopt", "sqp_c"),
            loop_duration=60.0,
            loop_batches={"float32": (256,)}, windows=(25, 400), iterations=(1, 2),
            pairs=((10, 2),), devices=(1, 2),
            sections=("compare", "acados", "loop", "throughput", "predictor", "growth"))


def _plan(quick, problems, batches, sections) -> dict:
    plan = dict(QUICK if quick else FULL)
    plan["sections"] = plan["sections"] if sections is None else tuple(sections)
    unknown = set(plan["sections"]) - set(SECTIONS)
    if unknown:
        raise ValueError(f"sections: unknown {sorted(unknown)}; expected some of {SECTIONS}")
    if problems is not None:
        plan["problems"] = plan["random"] = problems
    if batches is not None:
        plan["batches"] = tuple(batches)
    return plan


def _peers(config, problems, plan, cache_dir, base, log) -> dict:
    """Every solver of the comparison, built once and shared by sections 1 and 2 (base: the
    jaxnmpc peer already built)."""
    peers = {"jaxnmpc": base,
             "jaxnmpc_rti": own.make(config, problems, rti=True, log=log),
             "slsqp": slsqp.make(config, problems, log)}
    return peers | _casadi_peers(config, problems, plan, cache_dir, log)


def _casadi_peers(config, problems, plan, cache_dir, log, compiled: bool = True) -> dict:
    """The CasADi peers, whose model is built for the problems' live obstacles (a sphere-only
    set gets its own); compiled: the C-compiled SQP too, as the plan says."""
    peers = {}
    for key, make in (("ipopt", ipopt.make), ("sqp_qpoases", casadi_sqp.make_qpoases),
                      ("sqp_qrqp", casadi_sqp.make_qrqp)):
        peers[key] = make(config, problems, log)
        log(f"[bench] {key}: built in {peers[key].build_s:.1f} s")
    if not compiled:
        return peers
    if plan["compiled_c"] == "build" or casadi_sqp.compiled_is_cached(config, problems,
                                                                      cache_dir):
        peers["sqp_c"] = casadi_sqp.make_compiled(config, problems, log, cache_dir)
        log(f"[bench] sqp_c: {peers['sqp_c'].notes}, {peers['sqp_c'].build_s:.1f} s")
    else:
        log("[bench] sqp_c: not in the cache, left out of the quick run (`jaxnmpc bench` "
            "builds it)")
    return peers


def run(out: Path, quick: bool = False, problems: int | None = None, batches=None,
        log: Callable[[str], None] = print, sections=None, cache_dir: Path | None = None,
        install_acados: bool = False) -> dict:
    """Run the benchmark sections (default: all, or QUICK's) and write results/*.json and
    REPORT.md under `out`. cache_dir: where the C-compiled peer is kept (default: the
    compilation cache's directory). install_acados: make acados's environment first if there
    is none (else the acados section is skipped, with one line, where acados is missing)."""
    from jaxnmpc import cache, plotting

    plan = _plan(quick, problems, batches, sections)
    cache_dir = Path(cache_dir) if cache_dir else cache.default_dir() / "casadi"
    results_dir = out / "results"
    results_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    info = {"machine": machine(), "quick": quick,
            "plan": {k: v for k, v in plan.items() if k != "limits"} | {
                "limits": plan["limits"]}}
    m = info["machine"]
    log(f"[bench] {m['cpu']}, {m['cores']} cores, {m['backend']}, load {m['load_1min']}")
    config = f32(NMPCConfig.paper())
    res = {"machine": info}
    acados_python = acados.python()
    if "acados" in plan["sections"] and acados_python is None:
        if install_acados:
            acados_python = acados.install(log)
        else:
            log(acados.missing_line())
    if {"compare", "loop"} & set(plan["sections"]) or (
            "acados" in plan["sections"] and acados_python is not None):
        # the closed-loop problems come from jaxnmpc's own run of the rectangle scene, driven
        # like the peers' (loop.py): its B = 1 solve is compiled once for every section
        seed = random_problems(1)
        base = own.make(config, seed, log=log)
        _, harvested = loop.run(base, config, plan["problems"] * config.T, log,
                                keep_problems=True)
        if {"compare", "loop"} & set(plan["sections"]):
            peers = _peers(config, harvested, plan, cache_dir, base, log)
        sets = {"closed_loop": harvested, "random": random_problems(plan["random"])}
    if "compare" in plan["sections"]:
        res["compare"] = compare.compare(config, sets, list(peers.values()), plan["limits"], log)
        res["compare"]["amortised"] = own.amortised(config, harvested, plan["batches"], log)
        # the same problems without their box, whose exact distance is five sixths of the
        # CasADi model's Hessian (docs/benchmarks.md): jaxnmpc's programs are the same shapes
        spheres = {f"{k}_spheres": acados.sphere_only(v) for k, v in sets.items()}
        log("[bench] the sphere-only problems: the CasADi peers built without a box")
        shared = [peers[k] for k in ("jaxnmpc", "jaxnmpc_rti", "slsqp")]
        # (the interpreted ones: a second C build would add its minutes to every full run)
        casadi = _casadi_peers(config, spheres["closed_loop_spheres"], plan, cache_dir, log,
                               compiled=False)
        res["compare"]["spheres"] = compare.compare(config, spheres,
                                                    shared + list(casadi.values()),
                                                    plan["limits"], log)
        write_json(results_dir / "solvers.json", res["compare"])
    if "acados" in plan["sections"] and acados_python is not None:
        res["acados"] = acados.section(config, sets, plan["batches"], acados_python, log)
        write_json(results_dir / "acados.json", res["acados"])
    if "loop" in plan["sections"]:
        res["loop"] = {peers[k].label: loop.run(peers[k], config, plan["loop_duration"], log)[0]
                       for k in plan["loop_peers"] if k in peers}
        write_json(results_dir / "loop.json", res["loop"])
    if "throughput" in plan["sections"]:
        res["closed_loop"] = scaling.closed_loop_throughput(plan["loop_batches"], log=log)
        write_json(results_dir / "closed_loop.json", res["closed_loop"])
    if "predictor" in plan["sections"]:
        res["predictor"] = scaling.predictor_scaling(plan["windows"], plan["iterations"], log)
        write_json(results_dir / "predictor.json", res["predictor"])
    if "growth" in plan["sections"]:
        res["growth"] = scaling.growth(plan["pairs"], log)
        if "compare" in res:  # the paper's (5, 2): timed in section 1, warm-started in sequence
            res["growth"].insert(0, {"Np": config.Np, "Nc": config.Nc,
                                     "compile_s": peers["jaxnmpc"].build_s,
                                     "median_ms": 1e3 * res["compare"]["closed_loop"]["summary"][
                                         "jaxnmpc/warm"]["median_s"]})
        write_json(results_dir / "growth.json", res["growth"])
    if "scaleout" in plan["sections"]:
        res["scale_out"] = scaling.scale_out(plan["devices"], log=log)
        write_json(results_dir / "scale_out.json", res["scale_out"])
    info["total_s"] = time.perf_counter() - t_start
    info["load_1min_end"] = load()
    write_json(results_dir / "machine.json", info)
    plotting.benchmark(out, res)
    (out / "REPORT.md").write_text(report.report(res))
    log(f"[bench] wrote {out}/REPORT.md and {results_dir}/ in {info['total_s']:.0f} s")
    return res
