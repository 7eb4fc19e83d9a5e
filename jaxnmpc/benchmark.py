"""`jaxnmpc bench`: jaxnmpc against SciPy SLSQP and CasADi + IPOPT on the same problems, and how
jaxnmpc's own cost grows with batch, horizon and predictor window. Writes
benchmarks/results/*.json and benchmarks/REPORT.md with plots (docs/benchmarks.md).

Every figure excludes compilation (reported apart) and is a median of repeats. Solution quality
is judged by one referee: the float64 JAX cost and constraints of `nmpc.py`, which the CasADi
model reproduces to rounding (tests/test_casadi_reference.py).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import closed_loop as cl
from jaxnmpc import nmpc, scenarios
from jaxnmpc import predictor as pr
from jaxnmpc._io import write_json
from jaxnmpc.geometry import Obstacles, Sphere
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams

FEASIBLE = 1e-3  # [rad/s or m] largest violation that counts as feasible


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                       cpu)
    except OSError:
        pass
    import scipy

    versions = {"jax": jax.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
                "python": platform.python_version()}
    try:
        import casadi

        versions["casadi"] = casadi.__version__
    except ImportError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "backend": jax.default_backend(),
            "devices": len(jax.devices()), **versions}


def _f32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)


def _f64(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64)
                        if np.issubdtype(np.asarray(x).dtype, np.floating) else np.asarray(x),
                        tree)


# --- the problems: harvested from a closed-loop rectangle run ------------------------------------

def harvest(n: int, config: nmpc.NMPCConfig, log: Callable[[str], None] = print):
    """n NMPC problems from the first n steps of a rectangle run at paper settings: the states,
    the path ahead and the NN-predicted sphere, as the closed loop posed them.

    Returns:
      (x0 (n, 8), desired (n, Np, 3), Obstacles with sphere centres (n, Np, S, 3), run seconds
       per closed-loop step) in float32.
    """
    T = 0.5
    scene = _f32(scenarios.rectangle(duration=n * T))
    params = _f32(ArmParams.paper())
    sim = jax.jit(cl.simulate)
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    exe = sim.lower(scene, config, params, key).compile()
    log(f"[bench] closed-loop run for the problems: compiled in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    trace = jax.block_until_ready(exe(scene, config, params, key))
    step_s = (time.perf_counter() - t0) / n
    Np = config.Np
    idx = np.arange(n)[:, None] + 1 + np.arange(Np)[None, :]
    desired = jnp.asarray(np.asarray(scene.desired)[idx])
    x0 = jnp.concatenate([trace.q, trace.qd], axis=1)
    centres = jnp.swapaxes(trace.predicted_spheres, 1, 2)  # (n, Np, S, 3)
    obstacles = jax.vmap(lambda c: Obstacles(
        spheres=Sphere.__new__(Sphere).replace(center=c, radius=scene.sphere_radius),
        sphere_mask=scene.sphere_mask, boxes=scene.boxes, box_mask=scene.box_mask))(centres)
    return x0, desired, obstacles, step_s


def _problem(x0, desired, obstacles, i):
    from jaxnmpc.casadi_reference import Problem

    o = _f64(jax.tree.map(lambda x: x[i], obstacles))
    s, k = o.sphere_mask, o.box_mask
    return Problem(x0=_f64(x0[i]), desired=_f64(desired[i]), spheres=o.spheres.center[:, s],
                   radius=o.spheres.radius[s], box_center=o.boxes.center[k],
                   box_half=o.boxes.half_extents[k], box_rotation=o.boxes.rotation[k])


# --- the solvers ----------------------------------------------------------------------------------

def _referee(config: nmpc.NMPCConfig):
    """float64 cost and max violation of a (Nc, 4) U for problem data: the common judge."""
    params = _f64(ArmParams.paper())
    cfg = _f64(config)

    @jax.jit
    def judge(U, x0, desired, obstacles):
        pred = nmpc.predict(cfg, params, U, x0, desired, obstacles)
        return (nmpc.prediction_cost(cfg, pred, U),
                jnp.max(jnp.maximum(nmpc.constraints(cfg, pred), 0.0)))

    return judge


def run_jaxnmpc(config, x0, desired, obstacles, batches, log):
    """B = 1 latency over the problems in sequence (warm-started like the closed loop), then
    amortised time per solve at each batch size (problems tiled, each with its B = 1 warm start).
    """
    params = _f32(ArmParams.paper())
    n = x0.shape[0]
    single = jax.jit(nmpc.solve)
    t0 = time.perf_counter()
    exe1 = single.lower(config, params, x0[0], desired[0], jax.tree.map(lambda x: x[0], obstacles),
                        nmpc.initial_guess(config, jnp.float32)).compile()
    compile1 = time.perf_counter() - t0
    warm = nmpc.initial_guess(config, jnp.float32)
    U, times, warms = [], [], []
    for i in range(n):
        o = jax.tree.map(lambda x, i=i: x[i], obstacles)
        warms.append(warm)
        t0 = time.perf_counter()
        warm = jax.block_until_ready(exe1(config, params, x0[i], desired[i], o, warm))
        times.append(time.perf_counter() - t0)
        U.append(np.asarray(warm.U, np.float64))
    out = {"U": U, "times": times, "compile_s": {"1": compile1}, "amortised_s": {}}
    log(f"[bench] jaxnmpc B=1: compile {compile1:.1f} s, median {1e3 * np.median(times):.2f} ms")
    warm_stack = jax.tree.map(lambda *x: jnp.stack(x), *warms)
    batched = jax.jit(jax.vmap(nmpc.solve, in_axes=(None, None, 0, 0, 0, 0)))
    for B in batches:
        if B == 1:
            continue
        idx = np.arange(B) % n
        args = (x0[idx], desired[idx], *jax.tree.map(lambda x, idx=idx: x[idx],
                                                     (obstacles, warm_stack)))
        jax.block_until_ready(args)
        t0 = time.perf_counter()
        exe = batched.lower(config, params, *args).compile()
        out["compile_s"][str(B)] = time.perf_counter() - t0
        jax.block_until_ready(exe(config, params, *args))
        runs = []
        for _ in range(3 if B <= 1024 else 1):
            t0 = time.perf_counter()
            jax.block_until_ready(exe(config, params, *args))
            runs.append(time.perf_counter() - t0)
        out["amortised_s"][str(B)] = statistics.median(runs) / B
        log(f"[bench] jaxnmpc B={B}: compile {out['compile_s'][str(B)]:.1f} s, "
            f"{1e3 * out['amortised_s'][str(B)]:.3f} ms per solve")
    return out


def run_slsqp(config, x0, desired, obstacles, exact: bool, log):
    """scipy.optimize.minimize(method="SLSQP") warm-started from the previous solution, with
    exact JAX gradients (float64, jitted) or SciPy's own finite differences."""
    import scipy.optimize as so

    params = _f64(ArmParams.paper())
    cfg = _f64(config)
    Nc = config.Nc

    def flat_cost(u, x0, d, o):
        return nmpc.cost(cfg, params, u.reshape(Nc, 4), x0, d, o)

    def cons(u, x0, d, o):
        pred = nmpc.predict(cfg, params, u.reshape(Nc, 4), x0, d, o)
        return -nmpc.constraints(cfg, pred).reshape(-1)

    f, g = jax.jit(flat_cost), jax.jit(jax.grad(flat_cost))
    c, cj = jax.jit(cons), jax.jit(jax.jacfwd(cons))
    bounds = list(zip(np.tile(np.asarray(config.v_min, float), Nc),
                      np.tile(np.asarray(config.v_max, float), Nc), strict=True))
    u = np.zeros(4 * Nc)
    U, times = [], []
    for i in range(x0.shape[0]):
        data = (_f64(x0[i]), _f64(desired[i]), _f64(jax.tree.map(lambda x, i=i: x[i], obstacles)))
        if i == 0:  # compile outside the timing
            for fn in (f, g, c, cj):
                jax.block_until_ready(fn(u, *data))
        kw = dict(jac=lambda u, data=data: np.asarray(g(u, *data))) if exact else {}
        con = {"type": "ineq", "fun": lambda u, data=data: np.asarray(c(u, *data))}
        if exact:
            con["jac"] = lambda u, data=data: np.asarray(cj(u, *data))
        t0 = time.perf_counter()
        r = so.minimize(lambda u, data=data: float(f(u, *data)), u, method="SLSQP",
                        bounds=bounds, constraints=[con], options={"maxiter": 200, "ftol": 1e-10},
                        **kw)
        times.append(time.perf_counter() - t0)
        u = np.clip(r.x, *np.array(bounds).T)
        U.append(u.reshape(Nc, 4))
    log(f"[bench] SLSQP ({'exact' if exact else 'finite-difference'} gradients): median "
        f"{1e3 * np.median(times):.1f} ms")
    return {"U": U, "times": times}


def run_ipopt(config, x0, desired, obstacles, log):
    from jaxnmpc.casadi_reference import IpoptSolver

    first = _problem(x0, desired, obstacles, 0)
    solver = IpoptSolver(config, ArmParams.paper(), first.radius.shape[0],
                         first.box_center.shape[0])
    U0 = np.zeros((config.Nc, 4))
    U, times, stats = [], [], []
    for i in range(x0.shape[0]):
        problem = _problem(x0, desired, obstacles, i)
        t0 = time.perf_counter()
        U0, st = solver.solve(problem, U0)
        times.append(time.perf_counter() - t0)
        U.append(U0)
        stats.append(st)
    log(f"[bench] CasADi + IPOPT: build {solver.build_s:.1f} s, median "
        f"{1e3 * np.median(times):.1f} ms")
    return {"U": U, "times": times, "build_s": solver.build_s,
            "success": float(np.mean([s["success"] for s in stats]))}


def compare(config, x0, desired, obstacles, batches, log) -> dict:
    """Section 1: the same problems through every solver, judged by one referee."""
    results = {"jaxnmpc": run_jaxnmpc(config, x0, desired, obstacles, batches, log)}
    x0, desired, obstacles = _f64((x0, desired, obstacles))
    with jax.enable_x64(True):  # the references and the referee in float64
        results["slsqp_exact"] = run_slsqp(config, x0, desired, obstacles, True, log)
        results["slsqp_fd"] = run_slsqp(config, x0, desired, obstacles, False, log)
        results["ipopt"] = run_ipopt(config, x0, desired, obstacles, log)
        judge = _referee(config)
        n = x0.shape[0]
        cost = {k: np.zeros(n) for k in results}
        viol = {k: np.zeros(n) for k in results}
        for i in range(n):
            data = (x0[i], desired[i], jax.tree.map(lambda x, i=i: x[i], obstacles))
            for k, r in results.items():
                c, v = judge(jnp.asarray(r["U"][i], jnp.float64), *data)
                cost[k][i], viol[k][i] = float(c), float(v)
    feasible = {k: viol[k] <= FEASIBLE for k in results}
    best = np.min(np.stack([np.where(feasible[k], cost[k], np.inf) for k in results]), axis=0)
    summary = {}
    for k, r in results.items():
        gap = cost[k] / best - 1
        t = np.asarray(r["times"])
        summary[k] = {"median_s": float(np.median(t)), "p95_s": float(np.percentile(t, 95)),
                      "within_1pct_of_best": float(np.mean(feasible[k] & (gap <= 0.01))),
                      "median_gap": float(np.median(gap)), "max_gap": float(np.max(gap)),
                      "max_violation": float(np.max(viol[k])),
                      "feasible": float(np.mean(feasible[k]))}
        for extra in ("compile_s", "amortised_s", "build_s", "success"):
            if extra in r:
                summary[k][extra] = r[extra]
    j = summary["jaxnmpc"]
    fastest = min(j["amortised_s"].values()) if j["amortised_s"] else j["median_s"]
    summary["speedup"] = {
        "slsqp_exact_over_jaxnmpc_batched": summary["slsqp_exact"]["median_s"] / fastest,
        "ipopt_over_jaxnmpc_batched": summary["ipopt"]["median_s"] / fastest,
        "slsqp_exact_over_jaxnmpc_B1": summary["slsqp_exact"]["median_s"] / j["median_s"],
        "ipopt_over_jaxnmpc_B1": summary["ipopt"]["median_s"] / j["median_s"]}
    return {"problems": n, "summary": summary,
            "per_problem": {"cost": {k: v.tolist() for k, v in cost.items()},
                            "violation": {k: v.tolist() for k, v in viol.items()}}}


# --- jaxnmpc's own scaling ------------------------------------------------------------------------

def closed_loop_throughput(batches: dict, steps=10, log=print) -> list[dict]:
    """Section 2: scenario-steps per second of `simulate` on random scenes against batch size,
    {dtype name: batch sizes}."""
    from jaxnmpc import sweep

    rows = []
    for dtype, sizes in batches.items():
        with jax.enable_x64(dtype == "float64"):
            for B in sizes:
                scenes, _, _ = scenarios.random_scenes(0, B, duration=steps * 0.5)
                config = NMPCConfig.paper()
                trace, timing = sweep.monte_carlo(scenes, config)
                _, again = sweep.monte_carlo(scenes, config)  # cached: the run alone
                rows.append({"dtype": dtype, "batch": B, "compile_s": timing.compile_s,
                             "run_s": again.run_s,
                             "scenario_steps_per_s": B * steps / again.run_s})
                log(f"[bench] simulate {dtype} B={B}: compile {timing.compile_s:.1f} s, "
                    f"{rows[-1]['scenario_steps_per_s']:.0f} scenario-steps/s")
    return rows


_SCALEOUT = """
import json, sys, time
import jax
from jaxnmpc import scenarios, sweep
from jaxnmpc.nmpc import NMPCConfig
scenes, _, _ = scenarios.random_scenes(0, int(sys.argv[1]), duration=float(sys.argv[2]))
_, first = sweep.monte_carlo(scenes, NMPCConfig.paper())
_, again = sweep.monte_carlo(scenes, NMPCConfig.paper())
print("RESULT" + json.dumps(dict(devices=again.devices, compile_s=first.compile_s,
                                 run_s=again.run_s)))
"""


def scale_out(device_counts, batch=16, steps=10, log=print) -> list[dict]:
    """Monte-Carlo throughput on 1, 2, 4 ... forced host devices (one subprocess each: the
    device count is fixed when JAX starts)."""
    import subprocess
    import sys

    rows = []
    for d in device_counts:
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={d}",
               "JAX_PLATFORMS": "cpu"}
        proc = subprocess.run([sys.executable, "-c", _SCALEOUT, str(batch), str(steps * 0.5)],
                              env=env, capture_output=True, text=True, check=True)
        line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
        r = json.loads(line[len("RESULT"):])
        rows.append({**r, "batch": batch, "scenario_steps_per_s": batch * steps / r["run_s"]})
        log(f"[bench] Monte-Carlo on {d} forced host device(s): "
            f"{rows[-1]['scenario_steps_per_s']:.0f} scenario-steps/s")
    return rows


def predictor_scaling(windows, iterations, log=print) -> list[dict]:
    """Section 3: one predictor update against the window N and LM iterations per sample."""
    path = jax.vmap(scenarios.paper_obstacle)(jnp.arange(420) * 0.5).astype(jnp.float32)
    rows = []
    for N in windows:
        for it in iterations:
            cfg = pr.PredictorConfig(window=N, iterations=it)
            update = jax.jit(pr.update)
            s = pr.init(cfg, jax.random.PRNGKey(0), jnp.float32)
            t0 = time.perf_counter()
            s = jax.block_until_ready(update(s, path[0]))
            compile_s = time.perf_counter() - t0
            for k in range(1, N + 1):  # fill the window
                s = update(s, path[k])
            jax.block_until_ready(s)
            times = []
            for k in range(N + 1, N + 21):
                t0 = time.perf_counter()
                s = jax.block_until_ready(update(s, path[k % 420]))
                times.append(time.perf_counter() - t0)
            rows.append({"window": N, "iterations": it, "compile_s": compile_s,
                         "median_ms": 1e3 * statistics.median(times)})
            log(f"[bench] predictor N={N} iterations={it}: {rows[-1]['median_ms']:.3f} ms")
    return rows


def growth(pairs, log=print) -> list[dict]:
    """Section 4: B = 1 solve time against N_p and N_c on the problems' first state."""
    params = _f32(ArmParams.paper())
    rows = []
    for Np, Nc in pairs:
        config = _f32(NMPCConfig.paper(Np=Np, Nc=Nc))
        x0, desired, obstacles = _toy(params, Np)
        solve = jax.jit(nmpc.solve)
        t0 = time.perf_counter()
        exe = solve.lower(config, params, x0, desired, obstacles).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(exe(config, params, x0, desired, obstacles))
        times = []
        for _ in range(10):
            t0 = time.perf_counter()
            jax.block_until_ready(exe(config, params, x0, desired, obstacles))
            times.append(time.perf_counter() - t0)
        rows.append({"Np": Np, "Nc": Nc, "compile_s": compile_s,
                     "median_ms": 1e3 * statistics.median(times)})
        log(f"[bench] growth Np={Np} Nc={Nc}: compile {compile_s:.1f} s, "
            f"{rows[-1]['median_ms']:.2f} ms per solve")
    return rows


def _toy(params, Np):
    """The rectangle's start: its first state, the path ahead, the sphere of eq. (9) ahead."""
    scene = _f32(scenarios.rectangle(duration=Np * 0.5 + 0.5))
    x0 = jnp.concatenate([scene.q0, scene.qd0])
    desired = scene.desired[1:Np + 1]
    obstacles = Obstacles(spheres=Sphere.__new__(Sphere).replace(
        center=scene.sphere_centers[1:Np + 1], radius=scene.sphere_radius),
        sphere_mask=scene.sphere_mask, boxes=scene.boxes, box_mask=scene.box_mask)
    return x0, desired, obstacles


# --- the command ----------------------------------------------------------------------------------

SECTIONS = ("compare", "loop", "predictor", "growth", "scaleout")
# quick: the closed-loop step time comes from the run that poses the problems, and the sections
# that only recompile at other sizes are left out, to stay within 3 minutes here
QUICK = dict(problems=20, batches=(1, 16), windows=(25, 100), iterations=(2,),
             sections=("compare", "predictor"))
FULL = dict(problems=200, batches=(1, 16, 256, 1024, 4096),
            loop_batches={"float32": (1, 256), "float64": (1,)},
            windows=(25, 50, 100, 200, 400), iterations=(1, 2, 4),
            pairs=((10, 2), (20, 2), (40, 2), (10, 5)), devices=(1, 2, 4),
            sections=SECTIONS)


def run(out: Path, quick: bool = False, problems: int | None = None, batches=None,
        log: Callable[[str], None] = print, sections=None) -> dict:
    """Run the benchmark sections (default: all, or QUICK's) and write results/*.json and
    REPORT.md under `out`."""
    from jaxnmpc import plotting

    plan = dict(QUICK if quick else FULL)
    sections = plan["sections"] if sections is None else tuple(sections)
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ValueError(f"sections: unknown {sorted(unknown)}; expected some of {SECTIONS}")
    if problems is not None:
        plan["problems"] = problems
    if batches is not None:
        plan["batches"] = tuple(batches)
    results_dir = out / "results"
    results_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    info = {"machine": machine(), "quick": quick, "plan": {**plan, "sections": sections}}
    log(f"[bench] {info['machine']['cpu']}, {info['machine']['cores']} cores, "
        f"{info['machine']['backend']}")
    config = _f32(NMPCConfig.paper())
    res = {"machine": info}
    if "compare" in sections:
        x0, desired, obstacles, step_s = harvest(plan["problems"], config, log)
        res["compare"] = compare(config, x0, desired, obstacles, plan["batches"], log)
        res["compare"]["closed_loop_step_s"] = step_s
        write_json(results_dir / "solvers.json", res["compare"])
    if "loop" in sections:
        res["closed_loop"] = closed_loop_throughput(plan["loop_batches"], log=log)
        write_json(results_dir / "closed_loop.json", res["closed_loop"])
    if "predictor" in sections:
        res["predictor"] = predictor_scaling(plan["windows"], plan["iterations"], log)
        write_json(results_dir / "predictor.json", res["predictor"])
    if "growth" in sections:
        res["growth"] = growth(plan["pairs"], log)
        if "compare" in res:  # the paper's (5, 2) was timed there, warm-started in sequence
            j = res["compare"]["summary"]["jaxnmpc"]
            res["growth"].insert(0, {"Np": 5, "Nc": 2, "compile_s": j["compile_s"]["1"],
                                     "median_ms": 1e3 * j["median_s"]})
        write_json(results_dir / "growth.json", res["growth"])
    if "scaleout" in sections:
        res["scale_out"] = scale_out(plan["devices"], log=log)
        write_json(results_dir / "scale_out.json", res["scale_out"])
    info["total_s"] = time.perf_counter() - t_start
    write_json(results_dir / "machine.json", info)
    plotting.benchmark(out, res)
    (out / "REPORT.md").write_text(report(res))
    log(f"[bench] wrote {out}/REPORT.md and {results_dir}/ in {info['total_s']:.0f} s")
    return res


def _ms(s):
    return f"{1e3 * s:.3g}"


def report(res: dict) -> str:
    m = res["machine"]["machine"]
    lines = ["# Benchmarks", "",
             "Regenerated by `jaxnmpc bench" + (" --quick" if res["machine"]["quick"] else "")
             + "`; compilation excluded from every time and reported apart; medians of repeats.",
             "", f"Machine: {m['cpu']}, {m['cores']} cores, backend {m['backend']}; "
             + ", ".join(f"{k} {m[k]}" for k in ("jax", "scipy", "casadi", "numpy", "python")
                         if k in m) + ".", ""]
    if "compare" in res:
        c = res["compare"]
        s = c["summary"]
        lines += [f"## 1. Per solve, {c['problems']} problems from a closed-loop rectangle run",
                  "", "Paper settings (N_p = 5, N_c = 2, hard clearance constraint). Cost judged "
                  "in float64 by `nmpc.py`'s cost; *best* is the lowest feasible cost of all "
                  "solvers on that problem.", "",
                  "| solver | median ms | p95 ms | within 1% of best | max gap | "
                  "max violation | feasible |", "|---|---|---|---|---|---|---|"]
        names = {"jaxnmpc": "jaxnmpc float32, B = 1",
                 "slsqp_exact": "SLSQP, exact JAX gradients",
                 "slsqp_fd": "SLSQP, finite differences", "ipopt": "CasADi + IPOPT, exact"}
        for k, label in names.items():
            r = s[k]
            lines.append(f"| {label} | {_ms(r['median_s'])} | {_ms(r['p95_s'])} | "
                         f"{100 * r['within_1pct_of_best']:.0f}% | {100 * r['max_gap']:.2g}% | "
                         f"{r['max_violation']:.2g} | {100 * r['feasible']:.0f}% |")
        lines += ["", "jaxnmpc batched (amortised per solve):", "",
                  "| B | ms per solve | compile s |", "|---|---|---|"]
        lines += [f"| 1 | {_ms(s['jaxnmpc']['median_s'])} | "
                  f"{s['jaxnmpc']['compile_s']['1']:.1f} |"]
        for B, t in s["jaxnmpc"]["amortised_s"].items():
            lines.append(f"| {B} | {_ms(t)} | {s['jaxnmpc']['compile_s'][B]:.1f} |")
        sp = s["speedup"]
        lines += ["", "Speed-up of jaxnmpc (best batch): "
                  f"{sp['slsqp_exact_over_jaxnmpc_batched']:.1f}x over SLSQP with exact gradients, "
                  f"{sp['ipopt_over_jaxnmpc_batched']:.1f}x over CasADi + IPOPT; at B = 1: "
                  f"{sp['slsqp_exact_over_jaxnmpc_B1']:.1f}x and "
                  f"{sp['ipopt_over_jaxnmpc_B1']:.1f}x.", "",
                  "![time per solve](results/solvers.png)", ""]
    if "closed_loop" in res:
        lines += ["## 2. Closed-loop throughput", "",
                  "| dtype | B | scenario-steps/s | compile s |", "|---|---|---|---|"]
        lines += [f"| {r['dtype']} | {r['batch']} | {r['scenario_steps_per_s']:.0f} | "
                  f"{r['compile_s']:.1f} |" for r in res["closed_loop"]]
        lines += [""]
    if "predictor" in res:
        lines += ["## 3. Predictor update", "", "| window N | LM iterations | ms per update |",
                  "|---|---|---|"]
        lines += [f"| {r['window']} | {r['iterations']} | {r['median_ms']:.3f} |"
                  for r in res["predictor"]]
        lines += [""]
    if "growth" in res:
        lines += ["## 4. Growth with the horizons (B = 1)", "", "| N_p | N_c | ms per solve | "
                  "compile s |", "|---|---|---|---|"]
        lines += [f"| {r['Np']} | {r['Nc']} | {r['median_ms']:.2f} | {r['compile_s']:.1f} |"
                  for r in res["growth"]]
        lines += [""]
    if "scale_out" in res:
        lines += ["## 5. Scale-out: Monte-Carlo batch on forced host devices", "",
                  "16 random scenes of 5 s. The forced devices share this machine's cores, so "
                  "the gain is bounded by the core count.", "",
                  "| devices | scenario-steps/s | compile s |", "|---|---|---|"]
        lines += [f"| {r['devices']} | {r['scenario_steps_per_s']:.0f} | {r['compile_s']:.1f} |"
                  for r in res["scale_out"]]
        lines += [""]
    if "compare" in res:
        lines += ["One closed-loop step at B = 1 (the run that posed the problems): "
                  f"{1e3 * res['compare']['closed_loop_step_s']:.1f} ms.", ""]
    lines += [f"Total benchmark time: {res['machine'].get('total_s', float('nan')):.0f} s.", ""]
    return "\n".join(lines)
