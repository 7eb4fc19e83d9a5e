"""benchmarks/REPORT.md from the results of `jaxnmpc bench`."""

from __future__ import annotations

__all__ = ["ACADOS_MISSING", "FATROP", "ratios", "report"]

ACADOS_MISSING = ("acados is compared in section 1b when its environment exists (`jaxnmpc bench "
                  "--install-acados`).")
FATROP = ("fatrop is left out: it exploits the stage structure of a multiple-shooting optimal "
          "control problem, and this NMPC is single shooting over N_c = 2 moves (8 variables, "
          "one dense stage), so it has no structure for fatrop to use.")


def _ms(s) -> str:
    return "-" if s is None else f"{1e3 * s:.3g}"


def _mm(x) -> str:
    return "-" if x is None else f"{1e3 * x:.1f}"


def _g(x) -> str:
    return "-" if x is None else f"{x:.2g}"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _best_batched(c: dict) -> tuple[str, float] | None:
    """(B, seconds per solve) of jaxnmpc's fastest batch."""
    rows = c.get("amortised", {})
    if not rows:
        return None
    B = min(rows, key=lambda b: rows[b]["per_solve_s"])
    return B, rows[B]["per_solve_s"]


def ratios(c: dict, name: str = "closed_loop") -> list[dict]:
    """Each peer's median time per solve (closed-loop problems, warm) over jaxnmpc's at B = 1
    (warm), in RTI mode, and batched (best B)."""
    s = c[name]["summary"]
    own = s["jaxnmpc/warm"]["median_s"]
    rti = s.get("jaxnmpc_rti/warm", {}).get("median_s")
    best = _best_batched(c)
    rows = []
    for key in c["peers"]:
        if key.startswith("jaxnmpc"):
            continue
        t = s[f"{key}/warm"]["median_s"]
        rows.append({"peer": key, "median_s": t, "over_B1": t / own,
                     "over_rti": t / rti if rti else None,
                     "over_batched": t / best[1] if best else None})
    return rows


def _solver_table(c: dict, name: str) -> list[str]:
    s = c[name]["summary"]
    lines = ["| solver | start | problems | median ms | p95 ms | within 1e-3 of best | max gap | "
             "max violation | feasible | solver's success |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in s.items():
        peer, start = key.split("/")
        lines.append(f"| {c['peers'][peer]['label']} | {start} | {r['problems']} | "
                     f"{_ms(r['median_s'])} | {_ms(r['p95_s'])} | "
                     f"{_pct(r['within_1e-3_of_best'])} | {_g(r['max_gap'])} | "
                     f"{r['max_violation']:.2g} | {_pct(r['feasible'])} | "
                     + (_pct(r["success"]) if r.get("errors") is None
                        else f"{r['errors']} errors") + " |")
    return lines


def _compare(c: dict) -> list[str]:
    lines = ["## 1. Per solve: jaxnmpc against the peers", "",
             "Paper settings (N_p = 5, N_c = 2, hard clearance bound: one row per link-obstacle "
             "pair). Every answer is judged "
             "in float64 by `nmpc.py`'s cost and constraints (the CasADi model reproduces them "
             "to 1e-9, tests/test_casadi_reference.py); *best* is the lowest feasible cost any "
             "solver found for that problem; *warm* starts from the previous problem's solution "
             "(and multipliers) as in the closed loop, *cold* from U = 0. The slow interpreted "
             "peers ran on the first problems of each set only (column *problems*).", ""]
    titles = {"closed_loop": "problems posed by a closed-loop rectangle run",
              "random": "random problems of the same kind (the tests' generator)"}
    for name, title in titles.items():
        if name in c:
            lines += [f"### {c[name]['problems']} {title}", ""] + _solver_table(c, name) + [""]
    lines += ["Build (compile) time of each solver, apart from every time above:", "",
              "| solver | build s | |", "|---|---|---|"]
    lines += [f"| {p['label']} | {p['build_s']:.1f} | {p['notes']} |"
              for p in c["peers"].values()]
    if c.get("amortised"):
        lines += ["", "jaxnmpc batched (vmap, amortised per solve, cold starts):", "",
                  "| B | ms per solve | compile s |", "|---|---|---|"]
        lines += [f"| {B} | {_ms(r['per_solve_s'])} | {r['compile_s']:.1f} |"
                  for B, r in c["amortised"].items()]
    lines += ["", "Ratios: each peer's median time per solve (closed-loop problems, warm) over "
              "jaxnmpc's:", "", "| peer | median ms | / jaxnmpc B = 1 | / jaxnmpc RTI | "
              "/ jaxnmpc batched (best B) |", "|---|---|---|---|---|"]
    for r in ratios(c):
        f = lambda x: "-" if x is None else f"{x:.3g}x"  # noqa: E731
        lines.append(f"| {c['peers'][r['peer']]['label']} | {_ms(r['median_s'])} | "
                     f"{f(r['over_B1'])} | {f(r['over_rti'])} | {f(r['over_batched'])} |")
    best = _best_batched(c)
    if best:
        lines += ["", f"Best batch: B = {best[0]}, {_ms(best[1])} ms per solve."]
    lines += ["", "![time per solve](results/solvers.png)", "", FATROP, ""]
    if "spheres" in c:
        lines += _spheres(c)
    return lines


def _spheres(c: dict) -> list[str]:
    """Section 1's problems without their box, the CasADi peers built without one."""
    s = c["spheres"] | {"amortised": c.get("amortised")}
    lines = ["### The same problems without the box", "",
             "The box's exact distance (51 closed-form candidates per link, each differentiated "
             "twice) is five sixths of the CasADi model's Hessian; left out, the problems are "
             "ones both sides express well. jaxnmpc solves them in the same compiled programs "
             "(the box's slot masked); the CasADi peers are built for them.", ""]
    for name, title in (("closed_loop_spheres", "closed-loop problems"),
                        ("random_spheres", "random problems")):
        if name in s:
            lines += [f"#### {s[name]['problems']} {title}, sphere only", ""]
            lines += _solver_table(s, name) + [""]
    lines += ["Build time of the CasADi peers without the box:", "", "| solver | build s |",
              "|---|---|"]
    lines += [f"| {p['label']} | {p['build_s']:.1f} |" for k, p in s["peers"].items()
              if not k.startswith(("jaxnmpc", "slsqp"))]
    lines += ["", "Ratios without the box (closed-loop problems, warm; batched: the box set's "
              "best B, the same program):", "", "| peer | median ms | / jaxnmpc B = 1 | "
              "/ jaxnmpc RTI | / jaxnmpc batched |", "|---|---|---|---|---|"]
    f = lambda x: "-" if x is None else f"{x:.3g}x"  # noqa: E731
    for r in ratios(s, "closed_loop_spheres"):
        lines.append(f"| {s['peers'][r['peer']]['label']} | {_ms(r['median_s'])} | "
                     f"{f(r['over_B1'])} | {f(r['over_rti'])} | {f(r['over_batched'])} |")
    return lines + [""]


def _acados_ratios(a: dict) -> dict:
    """acados SQP's median time per solve over jaxnmpc's (closed-loop problems: warm; random:
    cold), at B = 1 and batched (best B)."""
    out = {}
    best = _best_batched(a)
    for name, start in (("closed_loop", "warm"), ("random", "cold")):
        if name not in a:
            continue
        s = a[name]["summary"]
        t = s[f"acados_sqp/{start}"]["median_s"]
        out[name] = {"start": start, "over_B1": t / s[f"jaxnmpc/{start}"]["median_s"],
                     "over_batched": t / best[1] if best else None}
    return out


def _acados(a: dict) -> list[str]:
    lines = ["## 1b. acados, on problems both sides express well", "",
             f"N_c = N_p = {a['Np']} (acados does not block moves), the sphere-only versions of "
             "section 1's problems (the box left out on both sides: its exact distance is 51 "
             "candidates, which acados's generated C would carry at every stage). acados: "
             "multiple shooting, acados's RK4 (ERK, 4 stages) of the closed-form ODE, the "
             "external cost's exact Hessian (projected to positive definite) without the "
             "dynamics' second derivatives, the voltage box as input bounds, the velocity box "
             "and the clearance bound (one row per link-sphere pair) soft with an exact l1 "
             "penalty, full-condensing HPIPM, "
             f"merit backtracking, KKT tolerance {a['tol']:g}, at most {a['max_iter']} SQP "
             "iterations; RTI is one SQP iteration from the shifted previous solution. Its wall "
             "time includes the Python interface's calls that set each problem; *acados ms* is "
             "its own timer. Judged by the same float64 referee as section 1.", ""]
    for name, title in (("closed_loop", "problems posed by a closed-loop rectangle run"),
                        ("random", "random problems")):
        if name not in a:
            continue
        lines += [f"### {a[name]['problems']} {title} (sphere only)", "",
                  "| solver | start | median ms | acados ms | median iterations | within 1e-3 of "
                  "best | median gap | feasible | solver's success |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for key, r in a[name]["summary"].items():
            peer, start = key.split("/")
            lines.append(f"| {a['peers'][peer]['label']} | {start} | {_ms(r['median_s'])} | "
                         f"{_ms(r.get('acados_median_s'))} | "
                         f"{r.get('median_iterations', '-')} | "
                         f"{_pct(r['within_1e-3_of_best'])} | {_g(r['median_gap'])} | "
                         f"{_pct(r['feasible'])} | {_pct(r['success'])} |")
        lines.append("")
    lines += ["| solver | build s |", "|---|---|"] + [
        f"| {p['label']} | {p['build_s']:.1f} |" for p in a["peers"].values()]
    if a.get("amortised"):
        lines += ["", "jaxnmpc batched at N_c = N_p (vmap, amortised, cold starts): "
                  + ", ".join(f"B = {B}: {_ms(r['per_solve_s'])} ms" for B, r in
                              a["amortised"].items()) + "."]
    lines += ["", "acados SQP's median time over jaxnmpc's:", "",
              "| problems | start | / jaxnmpc B = 1 | / jaxnmpc batched (best B) |",
              "|---|---|---|---|"]
    for name, r in _acados_ratios(a).items():
        f = lambda x: "-" if x is None else f"{x:.3g}x"  # noqa: E731
        lines.append(f"| {name} | {r['start']} | {f(r['over_B1'])} | {f(r['over_batched'])} |")
    return lines + [""]


def _loop(rows: dict) -> list[str]:
    lines = ["## 2. The peers inside the closed loop", "",
             "The rectangle scene with each solver as the controller: the same measurements, "
             "online predictors and plant, driven host-side one sample at a time "
             "(`jaxnmpc/bench/loop.py`); wall time per step is the whole sample (predictor "
             "update, solve, plant). Tracking after the 10-s transient.", "",
             "| controller | steps | RMS tracking mm | max tracking mm | min true clearance mm | "
             "collisions | unsuccessful solves | median ms / step | p95 ms / step |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, r in rows.items():
        lines.append(f"| {label} | {r['steps']} | {_mm(r['rms_tracking_error_m'])} | "
                     f"{_mm(r['max_tracking_error_m'])} | {_mm(r['min_clearance_m'])} "
                     f"| {r['collision_steps']} | {r['unsuccessful_solves']} | "
                     f"{_ms(r['median_step_s'])} | {_ms(r['p95_step_s'])} |")
    return lines + [""]


def _simple(title: str, header: str, rows: list[str], intro: str = "") -> list[str]:
    cols = header.count("|") - 1
    return ([title, ""] + ([intro, ""] if intro else []) + [header, "|" + "---|" * cols]
            + rows + [""])


def report(res: dict) -> str:
    info = res["machine"]
    m = info["machine"]
    lines = ["# Benchmarks", "",
             "Regenerated by `jaxnmpc bench" + (" --quick" if info["quick"] else "")
             + "`; compilation (and every peer's build) excluded from every time and reported "
             "apart; medians of repeats.", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, backend {m['backend']}; "
             + ", ".join(f"{k} {m[k]}" for k in ("jax", "scipy", "casadi", "numpy", "python")
                         if k in m) + f"; C compiler: {m.get('c_compiler')}.", ""]
    load = [x for x in (m.get("load_1min"), info.get("load_1min_end")) if x is not None]
    if load:
        lines += ["Load average (1 min) at the start and the end: "
                  + ", ".join(f"{x:.1f}" for x in load)
                  + (f" on {m['cores']} cores: the figures were taken under load."
                     if max(load) > 0.5 * m["cores"] else "."), ""]
    if "compare" in res:
        lines += _compare(res["compare"])
    if "acados" in res:
        lines += _acados(res["acados"])
    elif "compare" in res:
        lines += [ACADOS_MISSING, ""]
    if "loop" in res:
        lines += _loop(res["loop"])
    if "closed_loop" in res:
        lines += _simple("## 3. Closed-loop throughput", "| dtype | B | scenario-steps/s | "
                         "compile s |", [f"| {r['dtype']} | {r['batch']} | "
                                         f"{r['scenario_steps_per_s']:.0f} | {r['compile_s']:.1f} |"
                                         for r in res["closed_loop"]])
    if "predictor" in res:
        lines += _simple("## 4. Predictor update", "| window N | LM iterations | ms per update |",
                         [f"| {r['window']} | {r['iterations']} | {r['median_ms']:.3f} |"
                          for r in res["predictor"]])
    if "growth" in res:
        lines += _simple("## 5. Growth with the horizons (B = 1)",
                         "| N_p | N_c | ms per solve | compile s |",
                         [f"| {r['Np']} | {r['Nc']} | {r['median_ms']:.2f} | {r['compile_s']:.1f} |"
                          for r in res["growth"]])
    if "scale_out" in res:
        lines += _simple("## 6. Scale-out: Monte-Carlo batch on forced host devices",
                         "| devices | scenario-steps/s | compile s |",
                         [f"| {r['devices']} | {r['scenario_steps_per_s']:.0f} | "
                          f"{r['compile_s']:.1f} |" for r in res["scale_out"]],
                         "16 random scenes of 5 s. The forced devices share this machine's "
                         "cores, so the gain is bounded by the core count.")
    lines += [f"Total benchmark time: {info.get('total_s', float('nan')):.0f} s.", ""]
    return "\n".join(lines)
