"""Section 1: the same problems through every solver, cold and warm-started, judged by one
referee (`problems.referee`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc.bench.peer import Peer
from jaxnmpc.bench.problems import FEASIBLE, Problems, f64, referee
from jaxnmpc.bench.timing import timed

__all__ = ["compare", "judge", "starts", "summarise", "sweep", "WITHIN"]

WITHIN = 1e-3  # relative cost gap to the best that counts as equal quality


def sweep(peer: Peer, problems: Problems, warm: bool, limit: int | None = None) -> dict:
    """The peer over the first `limit` problems in sequence: each cold (U = 0), or warm-started
    from the previous problem's solution (as in the closed loop). {"U", "times", "success"}."""
    n = len(problems) if limit is None else min(limit, len(problems))
    state, U, times, success = None, [], [], []
    with jax.enable_x64(peer.x64):
        for i in range(n):
            _, run_s, (u, ok, new) = timed(peer.solve, problems, i, state)
            state = new if warm else None
            U.append(u)
            times.append(run_s)
            success.append(ok)
    return {"U": U, "times": times, "success": success}


def judge(config, problems: Problems, runs: dict) -> tuple[dict, dict]:
    """Per-problem float64 cost and max violation of each run's U, {key: (n_key,)}."""
    cost, viol = {}, {}
    with jax.enable_x64(True):
        check = referee(config)
        data = f64(problems)
        for key, r in runs.items():
            c, v = zip(*(check(jnp.asarray(u, jnp.float64), *Problems(*data).at(i))
                         for i, u in enumerate(r["U"])), strict=True)
            cost[key], viol[key] = np.array(c, float), np.array(v, float)
    return cost, viol


def summarise(runs: dict, cost: dict, viol: dict) -> dict:
    """median / p95 time, cost gap to the best feasible answer on each problem (over the runs
    that solved it; the gaps over the problems some run solved), quality and success rates."""
    n = max(len(c) for c in cost.values())
    best = np.full(n, np.inf)
    for k in cost:
        m = len(cost[k])
        best[:m] = np.minimum(best[:m], np.where(viol[k] <= FEASIBLE, cost[k], np.inf))
    out = {}
    for k, r in runs.items():
        m = len(cost[k])
        solved = np.isfinite(best[:m])  # a problem no solver answered feasibly has no best
        gap = np.where(solved, cost[k] / np.where(solved, best[:m], 1.0) - 1, np.nan)
        feasible = viol[k] <= FEASIBLE
        t = np.asarray(r["times"])
        # the compiled solver says nothing but errors: its success is the referee's alone
        reported = [s for s in r["success"] if s is not None]
        errors = int(sum(s is False for s in r["success"])) if None in r["success"] else None
        out[k] = {"problems": m, "median_s": float(np.median(t)),
                  "p95_s": float(np.percentile(t, 95)),
                  "within_1e-3_of_best": float(np.mean(feasible & (gap <= WITHIN))),
                  "median_gap": float(np.nanmedian(gap)) if solved.any() else None,
                  "max_gap": float(np.nanmax(gap)) if solved.any() else None,
                  "max_violation": float(np.max(viol[k])), "feasible": float(np.mean(feasible)),
                  "success": (float(np.mean(reported)) if reported and errors is None
                              else None), "errors": errors}
    return out


def starts(name: str) -> tuple[str, ...]:
    """The starts a problem set is run from: warm only where it is a sequence (the closed-loop
    problems, `closed_loop*`)."""
    return ("cold", "warm") if name.startswith("closed_loop") else ("cold",)


def compare(config, sets: dict[str, Problems], peers: list[Peer], limits: dict,
            log=print) -> dict:
    """Every peer on every problem set, from each of its `starts`. limits: {peer key: most
    problems per set} for the slow peers."""
    out = {}
    for name, problems in sets.items():
        runs = {}
        for peer in peers:
            for start in starts(name):
                key = f"{peer.key}/{start}"
                runs[key] = sweep(peer, problems, start == "warm", limits.get(peer.key))
                t = np.asarray(runs[key]["times"])
                log(f"[bench] {name} {key}: {len(t)} problems, median {1e3 * np.median(t):.2f} ms")
        cost, viol = judge(config, problems, runs)
        out[name] = {"problems": len(problems), "summary": summarise(runs, cost, viol),
                     "per_problem": {"cost": {k: v.tolist() for k, v in cost.items()},
                                     "violation": {k: v.tolist() for k, v in viol.items()}}}
    out["peers"] = {p.key: {"label": p.label, "build_s": p.build_s, "notes": p.notes}
                    for p in peers}
    return out
