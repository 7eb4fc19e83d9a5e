"""The one way the CasADi peers are built and driven: `casadi_reference`'s model (the same
cost, constraints and geometry as `nmpc.py`), one `Solver`, warm starts carrying the duals."""

from __future__ import annotations

from jaxnmpc.bench.peer import Peer
from jaxnmpc.bench.problems import casadi_problem

__all__ = ["compiled_path", "peer"]


def _model(config, problems, sym):
    from jaxnmpc.bench import casadi_reference
    from jaxnmpc.params import ArmParams

    first = casadi_problem(problems, 0)
    return casadi_reference.model(config, ArmParams.paper(), first.obstacles.sphere_count,
                                  first.obstacles.box_count, sym=sym)


def compiled_path(key, config, plugin, options, problems, cache_dir):
    import casadi as ca

    from jaxnmpc.bench import casadi_reference

    return casadi_reference.compiled_path(_model(config, problems, ca.MX), plugin, options, key,
                                          cache_dir)


def peer(key: str, label: str, config, plugin: str, options: dict, problems,
         compiled: bool = False, cache_dir=None, notes: str = "") -> Peer:
    import casadi as ca

    from jaxnmpc.bench import casadi_reference

    # generated C is made from the per-step MX graph: 5x less code than the expanded one
    m = _model(config, problems, ca.MX if compiled else ca.SX)
    solver = casadi_reference.Solver(m, plugin, options, compiled=compiled, cache_dir=cache_dir,
                                     name=key)

    def solve(problems, i, state):
        sol, stats = solver.solve(casadi_problem(problems, i), state)
        return sol.U, stats["success"], sol

    if compiled:
        first = solver.first_build_s
        notes = (notes + " " if notes else "") + (
            f"shared object loaded from the cache (its build: {first:.0f} s)" if solver.cached
            else "generated and compiled this run")
    return Peer(key, label, solve, solver.build_s, notes=notes)
