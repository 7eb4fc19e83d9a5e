"""The acados peer's side of `jaxnmpc bench`: run inside acados's own environment (its packaged
casadi 3.6 clashes with the casadi of the `bench` extra), it builds the paper's NMPC as an acados
OCP and solves a file of problems, timing each solve.

    python -m jaxnmpc.bench.acados_worker IN.npz OUT.npz

The OCP is what an acados user writes for this plant (docs/benchmarks.md): multiple shooting
over N = N_p = N_c stages (acados does not block moves), the state x = (q, qd) and, when moves
are weighted, the previous voltage; the dynamics are acados's RK4 (ERK) of
`casadi_reference`'s closed-form model over T (or, with the previous voltage, the same RK4 as a
discrete map); an external cost on each stage's state (eq. (5): the normalised
tracking and avoidance terms, from `casadi_reference.tip_terms`) with its exact Hessian but
not the dynamics' second derivatives; the voltage box (7) as input bounds; the velocity box (8)
and the clearance bound, one row per link-sphere pair (links 2-4: 3 rows, as
`nmpc.constraints`), as soft constraints with an exact (l1) penalty, so that a problem whose
joint already moves faster than its bound stays solvable, as jaxnmpc's elastic QP does.
SQP with merit backtracking, or SQP-RTI (one iteration); full-condensing HPIPM.

IN holds the problems (x0 (n, 8), desired (n, N, 3), spheres (n, N, 3), radius (n,)) and a
JSON spec (the NMPC's settings, the variants and the runs); OUT the plans U (n, N, 4), the
times, iterations and statuses of each run, and each variant's build time.
"""

from __future__ import annotations

import ctypes
import json
import os
import sys
import tempfile
import time
from typing import NamedTuple

import numpy as np

__all__ = ["main", "ocp", "P", "PAIRS", "SOFT_L1", "SOFT_L2", "Solver", "Stage", "stage",
           "stage_parameters", "UNBOUNDED"]

# l1 price per unit of violation of a softened bound [per rad/s, per m]: above any multiplier of
# these problems (the cost is O(1) per stage), so the penalty is exact; 1e3 converged no better
SOFT_L1 = 1e2
SOFT_L2 = 1e-2  # a small quadratic term keeps the slacks' QP strictly convex
UNBOUNDED = 1e3  # [m] upper bound of the clearance constraint


def _load_libraries() -> None:
    """acados's shared libraries, loaded globally before a generated solver that links them."""
    import acados

    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):
        ctypes.CDLL(os.path.join(acados.LIB_DIR, lib), mode=ctypes.RTLD_GLOBAL)


def _environment() -> None:
    import acados

    os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
    os.environ.setdefault("TERA_PATH", acados.TERA_PATH)


class Stage(NamedTuple):
    """One stage of the OCP in CasADi symbolics (what acados generates C from)."""

    x: object  # (8,) or (12,) state: q, qd and, when moves are weighted, the previous voltage
    u: object  # (4,) voltages [V]
    p: object  # (P,) the stage's parameters (`stage_parameters`)
    rate: object  # dx/dt of (q, qd), the closed-form model's
    next_x: object  # the discrete dynamics: the state after T
    cost: object  # the stage's share of eq. (5)
    terminal_cost: object  # the last stage's (no move)
    clearance: object  # smooth D_o at the stage's state [m], the cost's
    pairs: object  # (PAIRS,) each link-sphere distance at the stage's state [m], the bound's
    moves: bool  # whether the previous voltage is a state


P = 11  # per stage: desired tip (3), sphere centre (3) and radius, the weights (4): eq. (5)'s
# tracking and avoidance, moves, self-motion
PAIRS = 3  # links 2-4 and the one sphere: the clearance bound's rows per stage


def stage(config, params) -> Stage:
    """Eq. (5) on each stage's state (the stage after j moves meets desired[j - 1]), from
    `casadi_reference`'s model: its RK4 of the closed-form dynamics, distances and normalisation."""
    import casadi as ca

    from jaxnmpc.bench import casadi_reference as ref

    c = ref.scalars(config)
    moves = c["move_weight"] > 0
    x, u = ca.SX.sym("x", 8), ca.SX.sym("u", 4)
    u_prev = ca.SX.sym("u_prev", 4 if moves else 0)
    p = ca.SX.sym("p", P)
    des, sph, rad, w_track, w_avoid, w_move, w_self = p[0:3], p[3:6], p[6], p[7], p[8], p[9], p[10]
    empty = ca.SX(0, 1)
    dp, do, pairs = ref.tip_terms(config, params, 1, 0)(x[:4], des, sph, rad, empty, empty,
                                                        empty)
    track, avoid = ref.normalised(config, dp, do)
    terminal = w_track * track + w_avoid * avoid
    if c["self_motion_weight"] > 0:
        r = ref.self_motion(config, params, x)
        terminal = terminal + w_self * ca.dot(r, r)
    cost = terminal
    if moves:
        du = (u - u_prev) / ref.voltage_scale(config)
        cost = cost + w_move * ca.dot(du, du)
    f = ref.closed_form_state_derivative(params)
    next_x = ca.vertcat(ref.rk4(f, x, u, c["T"], config.substeps), u if moves else empty)
    return Stage(ca.vertcat(x, u_prev), u, p, f(x, u), next_x, cost, terminal, do, pairs,
                 moves)


def stage_parameters(config, desired, sphere, radius) -> np.ndarray:
    """(N + 1, P) each stage's parameters for one problem: desired (N, 3), sphere (N, 3) [m],
    radius (). Stage 0 (the given state) costs nothing, the self-motion term included; the last
    carries the terminal weight; moves are weighted between consecutive voltages (stages 1 ..
    N - 1)."""
    N = config.Np
    w = {k: float(np.asarray(getattr(config, k))) for k in ("Q", "R", "terminal_weight",
                                                           "move_weight", "self_motion_weight")}
    rows = []
    for j in range(N + 1):
        k = max(j - 1, 0)
        w_track = 0.0 if j == 0 else w["Q"] + (w["terminal_weight"] if j == N else 0.0)
        w_avoid = 0.0 if j == 0 else w["R"]
        w_move = w["move_weight"] if 1 <= j < N else 0.0
        w_self = 0.0 if j == 0 else w["self_motion_weight"]
        rows.append(np.concatenate([desired[k], sphere[k],
                                    [radius, w_track, w_avoid, w_move, w_self]]))
    return np.stack(rows)


def ocp(config, params, variant: dict):
    """The AcadosOcp of `config` (N_c = N_p) for one sphere and no box."""
    import casadi as ca
    from acados.acados_template import AcadosModel, AcadosOcp

    from jaxnmpc.bench import casadi_reference as ref

    N = config.Np
    c = ref.scalars(config)
    st = stage(config, params)
    model = AcadosModel()
    model.name = variant["name"]
    model.x, model.u, model.p = st.x, st.u, st.p
    if st.moves:  # the previous voltage is a discrete state
        model.disc_dyn_expr = st.next_x
    else:  # acados's own RK4 of the rate, with its forward sensitivities: the same RK4 as
        # `next_x`, and a third of the generated operations of differentiating it symbolically
        model.f_expl_expr = st.rate
        model.xdot = ca.SX.sym("xdot", 8)
    model.cost_expr_ext_cost = st.cost
    model.cost_expr_ext_cost_e = st.terminal_cost
    clearance = c["clearance_constraint"] > 0
    if clearance:
        model.con_h_expr = model.con_h_expr_e = st.pairs  # each pair >= d_safe
    o = AcadosOcp()
    o.model = model
    o.dims.N = N
    o.cost.cost_type = o.cost.cost_type_e = "EXTERNAL"
    o.parameter_values = np.zeros(P)
    cons = o.constraints
    nx = st.x.shape[0]
    cons.x0 = np.zeros(nx)
    cons.idxbu = np.arange(4)
    cons.lbu, cons.ubu = np.asarray(config.v_min, float), np.asarray(config.v_max, float)
    qd = np.arange(4, 8)
    cons.idxbx = cons.idxbx_e = qd
    cons.lbx = cons.lbx_e = np.asarray(config.qd_min, float)
    cons.ubx = cons.ubx_e = np.asarray(config.qd_max, float)
    if clearance:
        cons.lh = cons.lh_e = np.full(PAIRS, c["d_safe"])
        cons.uh = cons.uh_e = np.full(PAIRS, UNBOUNDED)
    # soft: with hard bounds 6 of 20 random problems ended in an infeasible QP
    cons.idxsbx = cons.idxsbx_e = np.arange(4)
    if clearance:
        cons.idxsh = cons.idxsh_e = np.arange(PAIRS)
    ns = 4 + PAIRS * int(clearance)  # the same l1 price on every softened row
    for side in ("zl", "zu", "zl_e", "zu_e"):
        setattr(o.cost, side, SOFT_L1 * np.ones(ns))
    for side in ("Zl", "Zu", "Zl_e", "Zu_e"):
        setattr(o.cost, side, SOFT_L2 * np.ones(ns))

    s = o.solver_options
    s.tf = N * c["T"]
    s.integrator_type = "DISCRETE" if st.moves else "ERK"
    s.sim_method_num_stages = 4  # classic RK4
    s.sim_method_num_steps = config.substeps
    s.nlp_solver_type = variant["nlp_solver_type"]
    s.qp_solver = "FULL_CONDENSING_HPIPM"
    # with an external cost, acados's "Gauss-Newton" is the cost's exact Hessian without the
    # second derivatives of the dynamics and constraints: the exact Lagrangian Hessian took as
    # many iterations, each twice as long (docs/benchmarks.md); projected to positive definite
    # where the avoidance term makes it indefinite (MIRROR did no better)
    s.hessian_approx = "GAUSS_NEWTON"
    s.regularize_method = "PROJECT"
    s.globalization = "MERIT_BACKTRACKING"
    s.nlp_solver_max_iter = variant.get("max_iter", 100)
    s.qp_solver_iter_max = 50
    s.qp_solver_warm_start = 1
    for field in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        setattr(s, f"nlp_solver_{field}", variant["tol"])
    s.print_level = 0
    return o, nx


class Solver:
    """One generated acados solver, driven a problem at a time."""

    def __init__(self, config, params, variant: dict, workdir: str):
        from acados.acados_template import AcadosOcpSolver

        t0 = time.perf_counter()
        self.ocp, self.nx = ocp(config, params, variant)
        self.config = config
        self.ocp.code_export_directory = os.path.join(workdir, variant["name"])
        cwd = os.getcwd()
        os.chdir(workdir)  # the generated code and the json land here
        try:
            self.solver = AcadosOcpSolver(self.ocp, json_file=f"{variant['name']}.json",
                                          verbose=False)
        finally:
            os.chdir(cwd)
        self.build_s = time.perf_counter() - t0
        self.N = config.Np

    def _set_problem(self, x0, desired, sphere, radius) -> None:
        s = self.solver
        x0 = np.concatenate([x0, np.zeros(self.nx - 8)])
        s.set(0, "lbx", x0)
        s.set(0, "ubx", x0)
        for j, p in enumerate(stage_parameters(self.config, desired, sphere, radius)):
            s.set(j, "p", p)
        if self.ocp.model.con_h_expr is not None:  # the current state's clearance is given
            s.constraints_set(0, "lh", np.full(PAIRS, -UNBOUNDED))

    def _start(self, x0, U) -> None:
        """The iterate from the plan U (N, 4): the states by the plan's first guess (x0 held)."""
        s = self.solver
        for j in range(self.N + 1):
            s.set(j, "x", np.concatenate([x0, np.zeros(self.nx - 8)]))
            if j < self.N:
                s.set(j, "u", U[j])

    def solve(self, x0, desired, sphere, radius, warm: bool):
        """(U (N, 4), wall s, acados's own s, iterations, status) of one problem; cold from
        U = 0 and zero multipliers, warm from the previous solve shifted by one stage."""
        s = self.solver
        t0 = time.perf_counter()
        self._set_problem(x0, desired, sphere, radius)
        if warm:
            x = [s.get(j, "x") for j in range(self.N + 1)]
            U = [s.get(j, "u") for j in range(self.N)]
            for j in range(self.N + 1):
                s.set(j, "x", x[min(j + 1, self.N)])
            for j in range(self.N):
                s.set(j, "u", U[min(j + 1, self.N - 1)])
        else:
            s.reset()
            self._start(x0, np.zeros((self.N, 4)))
        status = s.solve()
        U = np.stack([s.get(j, "u") for j in range(self.N)])
        wall = time.perf_counter() - t0
        return (U, wall, float(np.ravel(s.get_stats("time_tot"))[0]),
                int(np.ravel(s.get_stats("sqp_iter"))[0]), int(status))


def main(inp: str, out: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_platforms", "cpu")
    from jaxnmpc.nmpc import NMPCConfig
    from jaxnmpc.params import ArmParams

    _environment()
    _load_libraries()
    data = np.load(inp)
    spec = json.loads(str(data["spec"]))
    config = NMPCConfig.paper(**spec["config"])
    params = ArmParams.paper()
    results = {}
    with tempfile.TemporaryDirectory() as workdir:
        for variant in spec["variants"]:
            solver = Solver(config, params, variant, workdir)
            results[f"{variant['key']}/build_s"] = np.array(solver.build_s)
            for run in spec["runs"]:
                prefix = run["set"]
                idx = range(run["count"])
                rows = [solver.solve(data[f"{prefix}/x0"][i], data[f"{prefix}/desired"][i],
                                     data[f"{prefix}/spheres"][i], data[f"{prefix}/radius"][i],
                                     run["warm"] and i > 0) for i in idx]
                key = f"{variant['key']}/{prefix}/{'warm' if run['warm'] else 'cold'}"
                U, wall, own, iters, status = zip(*rows, strict=True)
                results.update({f"{key}/U": np.stack(U), f"{key}/wall_s": np.array(wall),
                                f"{key}/acados_s": np.array(own),
                                f"{key}/iterations": np.array(iters),
                                f"{key}/status": np.array(status)})
    np.savez(out, **results)


if __name__ == "__main__":
    main(*sys.argv[1:3])
