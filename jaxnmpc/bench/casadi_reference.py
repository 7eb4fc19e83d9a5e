"""The NMPC problem of `nmpc.py` written a second time, in CasADi symbolics, for the peers of
`jaxnmpc bench` (IPOPT, CasADi's SQP, the same compiled to C).

It is what a CasADi user would write, and an independent check of the JAX model: besides the
closed-form terms of `dynamics.py` in CasADi symbols (the peers' model, for speed), the dynamics
are derived a second time from the Lagrangian, by CasADi's algorithmic differentiation of the
kinetic energy of the thin rods (docs/model.md): M = d^2 T / d qd^2 and
C qd + G = d(dT/dqd)/dq qd - dT/dq + dV/dq; the tests hold the two to each other. The geometry is
`geometry.py`'s loop-free capsule-box distance (closed-form candidates) written once more.
Cost (5) with this project's terms (`nmpc.COST_TERMS`), the voltage box (7) as variable bounds,
the velocity box (8) and the optional clearance bound (one row per link-obstacle pair, as
`nmpc.constraints`) as constraints, with exact first and second derivatives. Needs
`pip install casadi` (the `bench` and `test` extras).

The model is built for S spheres and K boxes, all of them live: the problems it is given hold
the live slots only (`problems.casadi_problem`), so an empty slot, which `nmpc.py` keeps at
`geometry.FAR` (its pair rows never active), has no row here at all.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import jax
import numpy as np

from jaxnmpc import dynamics
from jaxnmpc.geometry import Obstacles
from jaxnmpc.nmpc import SELF_MOTION_DAMPING, NMPCConfig
from jaxnmpc.params import ArmParams

__all__ = ["C_FLAGS", "CASADI_MATH", "closed_form_state_derivative", "compiled_path", "DYNAMICS",
           "joint_positions", "Model", "model", "normalised", "pair_count", "parameters", "Problem",
           "rk4", "scalars", "segment_box_distance", "segment_point_distance", "self_motion",
           "Solver", "SQRT_FLOOR", "stage", "state_derivative", "tip_terms", "voltage_scale",
           "Warm"]


def _np(x):
    return np.asarray(x, float)


def joint_positions(p: ArmParams, q):
    """Shoulder, elbow, wrist and tip as four 3-vectors (eq. 1)."""
    l = _np(p.lengths)
    phi = [q[1], q[1] + q[2], q[1] + q[2] + q[3]]
    rho, z = [0], [0]
    for i in range(3):
        rho.append(rho[-1] + l[i + 1] * ca.cos(phi[i]))
        z.append(z[-1] + l[i + 1] * ca.sin(phi[i]))
    return [ca.vertcat(ca.cos(q[0]) * r, ca.sin(q[0]) * r, zi) for r, zi in zip(rho, z,
                                                                               strict=True)]


def state_derivative(p: ArmParams) -> ca.Function:
    """f(x, V) -> dx/dt for x = (q, qd), from the Lagrangian."""
    q, qd, V = ca.SX.sym("q", 4), ca.SX.sym("qd", 4), ca.SX.sym("V", 4)
    m, l, r = _np(p.masses), _np(p.lengths), _np(p.gear)
    pts = joint_positions(p, q)
    vel = [ca.jtimes(x, q, qd) for x in pts]
    T = (1.0 / 3.0) * m[0] * l[0] ** 2 * qd[0] ** 2  # link 1 spins: (1/2)(2/3) m1 l1^2 qd1^2
    Vg = 0
    for i in range(3):  # links 2-4, uniform rods between consecutive joint points
        va, vb = vel[i], vel[i + 1]
        T += m[i + 1] / 6.0 * (ca.dot(va, va) + ca.dot(va, vb) + ca.dot(vb, vb))
        Vg += float(p.g) * m[i + 1] * 0.5 * (pts[i][2] + pts[i + 1][2])
    T += 0.5 * ca.sum1(_np(p.J_m) * (qd / r) ** 2)  # rotors behind the gears
    M, dTdqd = ca.hessian(T, qd)
    h = ca.jacobian(dTdqd, q) @ qd - ca.gradient(T, q) + ca.gradient(Vg, q)
    Ra, KE, KT, Bm = _np(p.R_a), _np(p.K_E), _np(p.K_T), _np(p.B_m)
    friction = _np(p.viscous) * qd + _np(p.coulomb) * ca.tanh(qd / float(p.coulomb_speed))
    rhs = KT * V / (Ra * r) - (Bm + KE * KT / Ra) * qd / r**2 - friction
    qdd = ca.solve(M, rhs - h)
    return ca.Function("f", [ca.vertcat(q, qd), V], [ca.vertcat(qd, qdd)])


# the functions dynamics.py's closed form calls besides arithmetic, in CasADi's symbols
CASADI_MATH = dynamics.Math(ca.cos, ca.sin, ca.tanh, lambda xs: ca.vertcat(*xs))


def closed_form_state_derivative(p: ArmParams) -> ca.Function:
    """f(x, V) -> dx/dt for x = (q, qd): `dynamics.py`'s closed-form model itself, evaluated on
    CasADi symbols: the model a CasADi expert writes for speed, 308 SX nodes against the
    Lagrangian's 1550 (its cost Hessian over the horizon: 5x fewer nodes, docs/benchmarks.md).
    `state_derivative` stays the independent derivation that the tests hold it to."""
    q, qd, V = ca.SX.sym("q", 4), ca.SX.sym("qd", 4), ca.SX.sym("V", 4)
    numbers = jax.tree.map(np.asarray, p)  # NumPy, not JAX, beside CasADi's symbols
    qdd = dynamics.joint_acceleration(numbers, q, qd, V, CASADI_MATH)
    return ca.Function("f", [ca.vertcat(q, qd), V], [ca.vertcat(qd, qdd)])


DYNAMICS = {"closed_form": closed_form_state_derivative, "lagrangian": state_derivative}


def rk4(f: ca.Function, x, V, dt, substeps: int):
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, V)
        k2 = f(x + 0.5 * h * k1, V)
        k3 = f(x + 0.5 * h * k2, V)
        k4 = f(x + h * k3, V)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


# --- geometry: geometry.py's distances, in symbolics ----------------------------------------------

SQRT_FLOOR = 1e-24  # [m^2] under each root: a finite derivative at 0, the value off by <= 1e-12 m


def _norm(sq):
    return ca.sqrt(sq + SQRT_FLOOR)


def segment_point_distance(a, b, p):
    """Distance from point p to segment [a, b] (3-vectors); a == b is allowed."""
    ab, ap = b - a, p - a
    denom = ca.dot(ab, ab)
    ok = denom > 0
    t = ca.fmin(ca.fmax(ca.if_else(ok, ca.dot(ap, ab) / ca.if_else(ok, denom, 1.0), 0.0), 0.0),
                1.0)
    r = ap - t * ab
    return _norm(ca.dot(r, r))


def _local_sdf(x, h):
    """Signed distance of a point x in box coordinates to the box [-h, h]."""
    excess = ca.fabs(x) - h
    pos = ca.fmax(excess, 0.0)
    return _norm(ca.dot(pos, pos)) + ca.fmin(ca.mmax(excess), 0.0)


def _ratio(num, den):
    ok = ca.fabs(den) > 0
    return ca.if_else(ok, num / ca.if_else(ok, den, 1.0), 0.0)


def _box_candidates(a, d, h) -> list:
    """The 51 points of [0, 1] where the box's signed distance along a + s d can be smallest,
    in box coordinates (a, d, h: 3-vectors): as `geometry._box_candidates`, whose docstring
    derives them (ends, breakpoints, the stationary point of the quadratic piece after each
    start, crossings of two of the six lines)."""
    c = [a[i] - h[i] for i in range(3)] + [-a[i] - h[i] for i in range(3)]
    m = [d[i] for i in range(3)] + [-d[i] for i in range(3)]
    breaks = [_ratio(-c[i], m[i]) for i in range(6)]
    stationary = []
    for r, start in enumerate([0.0] + breaks):
        num, den = 0.0, 0.0
        for i in range(6):
            value = c[i] + m[i] * start
            # a line on its own breakpoint counts when it rises
            live = (m[i] > 0) if r == i + 1 else ca.logic_or(value > 0,
                                                              ca.logic_and(value == 0, m[i] > 0))
            num += ca.if_else(live, c[i] * m[i], 0.0)
            den += ca.if_else(live, m[i] * m[i], 0.0)
        stationary.append(_ratio(-num, den))
    crossings = [_ratio(c[j] - c[i], m[i] - m[j]) for i in range(6) for j in range(6)]
    return [ca.fmin(ca.fmax(s, 0.0), 1.0) for s in [0.0, 1.0] + breaks + stationary + crossings]


def segment_box_distance(a, b, center, half, rot):
    """min over s in [0, 1] of the box's signed distance at a + s (b - a), as
    `geometry.segment_box_distance`: the least value over the closed-form candidates. rot: (3, 3)
    box-to-world. Its derivative is that of the candidate attaining the minimum, whose position
    is itself a closed form of the segment: exact first and second derivatives."""
    la = rot.T @ (a - center)
    ld = rot.T @ (b - center) - la
    values = [_local_sdf(la + s * ld, half) for s in _box_candidates(la, ld, half)]
    return ca.mmin(ca.vertcat(*values))


# --- the problem ---------------------------------------------------------------------------------

class Problem(NamedTuple):
    """One NMPC instance in NumPy float64: `solver.Problem`'s fields, with only the live
    obstacle slots (the model is built for S spheres and K boxes, all of them live)."""

    x0: np.ndarray  # (8,)
    desired: np.ndarray  # (Np, 3)
    obstacles: Obstacles  # sphere centres (Np, S, 3) predicted, radii (S,); boxes (K, ...)


def parameters(problem: Problem) -> np.ndarray:
    """The problem's numbers in the order of `Model.p`: x0, desired, sphere centres, radii, box
    centres, half extents, rotations (row-major)."""
    o = problem.obstacles
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in (
        problem.x0, problem.desired, o.spheres.center, o.spheres.radius, o.boxes.center,
        o.boxes.half_extents, o.boxes.rotation)])


class Model(NamedTuple):
    """The NLP in U, for problems of fixed shapes (Np, Nc, S spheres, K boxes)."""

    U: ca.SX | ca.MX  # (4 Nc,) decision variables, moves in sequence [V]
    p: ca.SX | ca.MX  # the problem's numbers (`parameters`)
    cost: ca.SX | ca.MX  # () eq. (5) and the optional terms, as `nmpc.prediction_cost`
    # (Np * (8 + P),) `nmpc.constraints` row-major, P = 3 (S + K) link-obstacle pairs: c <= 0
    constraints: ca.SX | ca.MX
    g: ca.SX | ca.MX  # the NLP's constraints: each step's qd (4) and, when on, its P pairs
    lbg: np.ndarray
    ubg: np.ndarray
    lbx: np.ndarray  # (4 Nc,) voltage box (7)
    ubx: np.ndarray


def scalars(config: NMPCConfig) -> dict:
    return {k: float(np.asarray(getattr(config, k))) for k in (
        "T", "Q", "R", "dp_min", "dp_max", "do_min", "do_max", "d_safe", "move_weight",
        "self_motion_weight", "terminal_weight", "clearance_temperature", "dp_smoothing",
        "clearance_constraint")}


def _soft_min(d, tau):
    """-tau log sum exp(-d / tau), shifted by the minimum so that nothing underflows."""
    dmin = ca.mmin(d)
    return dmin - tau * ca.log(ca.sum1(ca.exp(-(d - dmin) / tau)))


def pair_count(S: int, K: int) -> int:
    """P, the link-obstacle pairs of one pose: links 2-4 times the S + K obstacles
    (`nmpc.pair_count`)."""
    return 3 * (S + K)


def tip_terms(config: NMPCConfig, params: ArmParams, S: int, K: int) -> ca.Function:
    """The cost's two distances and the clearance bound's pairs at one pose, as an SX function:
    (q (4,), desired (3,), sphere centres (3 S,), radii (S,), box centres (3 K,), half extents
    (3 K,), rotations (9 K,) row-major) -> (D_p, smooth D_o, each link-obstacle distance
    (P,)), the pairs in `geometry.link_distances`'s order flattened row-major: for each of links
    2-4, the spheres then the boxes."""
    q, des = ca.SX.sym("q", 4), ca.SX.sym("desired", 3)
    sph, rad = ca.SX.sym("spheres", 3 * S), ca.SX.sym("radius", S)
    bc, bh, br = ca.SX.sym("box_c", 3 * K), ca.SX.sym("box_h", 3 * K), ca.SX.sym("box_R", 9 * K)
    c = scalars(config)
    radii = _np(params.radii)
    pts = joint_positions(params, q)
    e = pts[3] - des
    eps = c["dp_smoothing"]
    d = []
    for link in range(1, 4):  # links 2-4 (geometry.py: link 1 cannot move)
        a, b = pts[link - 1], pts[link]
        for s in range(S):
            d.append(segment_point_distance(a, b, sph[3 * s: 3 * s + 3]) - radii[link] - rad[s])
        for k in range(K):
            rot = ca.reshape(br[9 * k: 9 * k + 9], 3, 3).T  # row-major in
            d.append(segment_box_distance(a, b, bc[3 * k: 3 * k + 3], bh[3 * k: 3 * k + 3], rot)
                     - radii[link])
    pairs = ca.vertcat(*d)
    do = _soft_min(pairs, c["clearance_temperature"])
    return ca.Function("tip_terms", [q, des, sph, rad, bc, bh, br],
                       [ca.sqrt(ca.dot(e, e) + eps**2) - eps, do, pairs])


def stage(config: NMPCConfig, params: ArmParams, S: int, K: int,
          dynamics: str = "closed_form") -> ca.Function:
    """One horizon step as an SX function: (x (8,), V (4,), desired (3,), sphere centres (3 S,),
    radii (S,), box centres (3 K,), half extents (3 K,), rotations (9 K,) row-major) ->
    (next state (8,), D_p, smooth D_o, the link-obstacle distances (P,) of `tip_terms`).
    dynamics: a key of DYNAMICS."""
    f = DYNAMICS[dynamics](params)
    terms = tip_terms(config, params, S, K)
    x, V, des = ca.SX.sym("x", 8), ca.SX.sym("V", 4), ca.SX.sym("desired", 3)
    sph, rad = ca.SX.sym("spheres", 3 * S), ca.SX.sym("radius", S)
    bc, bh, br = ca.SX.sym("box_c", 3 * K), ca.SX.sym("box_h", 3 * K), ca.SX.sym("box_R", 9 * K)
    x1 = rk4(f, x, V, scalars(config)["T"], config.substeps)
    dp, do, pairs = terms(x1[:4], des, sph, rad, bc, bh, br)
    return ca.Function("stage", [x, V, des, sph, rad, bc, bh, br], [x1, dp, do, pairs])


def self_motion(config: NMPCConfig, params: ArmParams, x):
    """(4,) the joint velocity's self-motion at the state x (8,) in half velocity ranges: the
    part of q' that moves no tip, q' - J^T (J J^T + damping^2 I)^-1 J q' (`nmpc.self_motion`),
    J the tip's Jacobian of `joint_positions`."""
    q = ca.SX.sym("q", 4)
    jac = ca.Function("jacobian", [q], [ca.jacobian(joint_positions(params, q)[3], q)])(x[:4])
    half = 0.5 * (_np(config.qd_max) - _np(config.qd_min))
    qd = x[4:8] / half
    tip_rate = ca.mtimes(jac, qd)
    gram = ca.mtimes(jac, jac.T) + SELF_MOTION_DAMPING**2 * ca.DM.eye(3)
    return qd - ca.mtimes(jac.T, ca.solve(gram, tip_rate))


def normalised(config: NMPCConfig, dp, do):
    """Eq. (5)'s tracking and avoidance terms of D_p and D_o, each normalised to [0, 1] over
    its range."""
    c = scalars(config)
    track = (ca.exp(dp) - np.exp(c["dp_min"])) / (np.exp(c["dp_max"]) - np.exp(c["dp_min"]))
    avoid = (ca.exp(-do) - np.exp(-c["do_max"])) / (np.exp(-c["do_min"]) - np.exp(-c["do_max"]))
    return track, avoid


def voltage_scale(config: NMPCConfig) -> np.ndarray:
    """(4,) half the voltage range: the unit of a move (`nmpc.voltage_scale`)."""
    return 0.5 * (_np(config.v_max) - _np(config.v_min))


def model(config: NMPCConfig, params: ArmParams, S: int, K: int, sym=ca.SX,
          dynamics: str = "closed_form") -> Model:
    """Cost, constraints and bounds of `nmpc.py`'s problem for S spheres and K boxes, every
    slot live (the clearance bound: one row per link-obstacle pair). sym: ca.SX inlines every
    step into one expression graph; ca.MX calls the SX `stage` function once per step, so that
    derivatives (and generated C) are made per step and shared across the horizon. dynamics:
    the peers' closed-form ODE, or "lagrangian", the independent derivation (DYNAMICS)."""
    Np, Nc = config.Np, config.Nc
    step = stage(config, params, S, K, dynamics)
    U = sym.sym("U", 4 * Nc)
    x0, des = sym.sym("x0", 8), sym.sym("desired", 3 * Np)
    sph, rad = sym.sym("spheres", 3 * Np * S), sym.sym("radius", S)
    bc, bh, br = sym.sym("box_c", 3 * K), sym.sym("box_h", 3 * K), sym.sym("box_R", 9 * K)
    c = scalars(config)
    qd_lo, qd_hi = _np(config.qd_min), _np(config.qd_max)
    clearance_on = c["clearance_constraint"] > 0
    P = pair_count(S, K)
    x, J, g, lbg, ubg, cons = x0, 0, [], [], [], []
    for j in range(Np):
        v = U[4 * min(j, Nc - 1): 4 * min(j, Nc - 1) + 4]
        x, dp, do, pairs = step(x, v, des[3 * j: 3 * j + 3], sph[3 * j * S: 3 * (j + 1) * S],
                                rad, bc, bh, br)
        track, avoid = normalised(config, dp, do)
        weight = c["Q"] + (c["terminal_weight"] if j == Np - 1 else 0.0)
        J += weight * track + c["R"] * avoid
        if c["self_motion_weight"] > 0:
            r = self_motion(config, params, x)
            J += c["self_motion_weight"] * ca.dot(r, r)
        qd = x[4:]
        cons += [qd - qd_hi, qd_lo - qd,
                 c["d_safe"] - pairs if clearance_on else -1.0 + 0 * pairs]
        g.append(qd)
        lbg += list(qd_lo)
        ubg += list(qd_hi)
        if clearance_on:  # each pair >= d_safe: the exact minimum D_o is
            g.append(pairs)
            lbg += [c["d_safe"]] * P
            ubg += [np.inf] * P
    scale = voltage_scale(config)
    for j in range(1, Nc):
        dU = (U[4 * j: 4 * j + 4] - U[4 * j - 4: 4 * j]) / scale
        J += c["move_weight"] * ca.dot(dU, dU)
    return Model(U=U, p=ca.vertcat(x0, des, sph, rad, bc, bh, br), cost=J,
                 constraints=ca.vertcat(*cons), g=ca.vertcat(*g), lbg=np.array(lbg),
                 ubg=np.array(ubg), lbx=np.tile(_np(config.v_min), Nc),
                 ubx=np.tile(_np(config.v_max), Nc))


# --- the solvers --------------------------------------------------------------------------------

class Warm(NamedTuple):
    """A solve's primal and dual solution, to warm-start the next one."""

    U: np.ndarray  # (Nc, 4) [V]
    lam_x: np.ndarray  # (4 Nc,) multipliers of the voltage box
    lam_g: np.ndarray  # multipliers of Model.g


class Solver:
    """An `nlpsol` of the Model built once; `solve` per problem, warm-started.

    compiled: generate the whole solver as C (`Function.generate`), build it with the system C
    compiler (`$CC`, else `cc`, -O1) and load it back (`external`): what an embedded user ships.
    The shared object is kept in `cache_dir` under a hash of the NLP, the options and the CasADi
    version, so a later run loads it; `build_s` is this run's time to get it (codegen and
    compiler, or the load), `cached` says which.
    """

    def __init__(self, m: Model, plugin: str, options: dict, compiled: bool = False,
                 cache_dir: Path | None = None, name: str = "nmpc"):
        t0 = time.perf_counter()
        self.model, self.plugin, self.compiled, self.cached = m, plugin, compiled, False
        self.n = m.U.shape[0]
        self.cost = ca.Function("cost", [m.U, m.p], [m.cost])
        if compiled:
            self.solver, self.cached = _build_c(m, plugin, options, name, cache_dir)
            self.first_build_s = _build_seconds(compiled_path(m, plugin, options, name,
                                                             cache_dir or "."))
        else:
            self.solver = ca.nlpsol(name, plugin, _nlp(m), options)
        self.build_s = time.perf_counter() - t0

    def solve(self, problem: Problem, warm: Warm | None = None) -> tuple[Warm, dict]:
        """(solution, {"success", "iterations", "status"}); cold from U = 0 without `warm`.
        The compiled solver reports no statistics: its success is None (judged by the referee),
        False where it returned an error."""
        args = dict(p=parameters(problem), lbx=self.model.lbx, ubx=self.model.ubx,
                    lbg=self.model.lbg, ubg=self.model.ubg)
        if warm is None:
            args["x0"] = np.zeros(self.n)
        else:
            args.update(x0=np.ravel(warm.U), lam_x0=warm.lam_x, lam_g0=warm.lam_g)
        try:
            out = self.solver(**args)
        except RuntimeError:
            # the generated C returns an error code where the interpreted solver reports a
            # failure: hold the start (the warm start, or U = 0) as a failed solve
            start = warm or Warm(np.zeros((self.n // 4, 4)), np.zeros(self.n),
                                 np.zeros(self.model.lbg.shape[0]))
            return start, {"success": False, "iterations": None, "status": "error"}
        sol = Warm(np.asarray(out["x"]).reshape(-1, 4), np.asarray(out["lam_x"]).ravel(),
                   np.asarray(out["lam_g"]).ravel())
        if self.compiled:
            return sol, {"success": None, "iterations": None, "status": "compiled"}
        st = self.solver.stats()
        return sol, {"success": bool(st["success"]), "iterations": int(st["iter_count"]),
                     "status": st["return_status"]}

    def objective(self, problem: Problem, U: np.ndarray) -> float:
        return float(self.cost(np.ravel(U), parameters(problem)))


C_FLAGS = ("-O1", "-fPIC", "-shared")  # -O2 takes minutes longer on this much generated code


def _nlp(m: Model) -> dict:
    return {"x": m.U, "p": m.p, "f": m.cost, "g": m.g}


def compiled_path(m: Model, plugin: str, options: dict, name: str, cache_dir: Path) -> Path:
    """Where the shared object of this solver is (or would be) cached."""
    nlp = ca.Function("nlp", [m.U, m.p], [m.cost, m.g])
    key = "\n".join([ca.__version__, plugin, repr(sorted(options.items())), " ".join(C_FLAGS),
                     nlp.serialize()])
    return Path(cache_dir) / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.so"


def _build_c(m: Model, plugin: str, options: dict, name: str, cache_dir: Path | None):
    """(the solver compiled to C and loaded back, whether the shared object was cached)."""
    cache_dir = Path(cache_dir or tempfile.mkdtemp())
    cache_dir.mkdir(parents=True, exist_ok=True)
    lib = compiled_path(m, plugin, options, name, cache_dir)
    _wait_for_other_build(lib)
    cached = lib.exists()
    if not cached:
        t0 = time.perf_counter()
        marker = lib.with_suffix(".building")
        marker.write_text(str(os.getpid()))
        solver = ca.nlpsol(name, plugin, _nlp(m), options)
        with tempfile.TemporaryDirectory() as tmp:
            cwd = os.getcwd()
            os.chdir(tmp)  # generate writes into the working directory
            try:
                solver.generate(f"{name}.c", {"with_header": False})
            finally:
                os.chdir(cwd)
            partial = lib.with_suffix(f".{os.getpid()}.tmp")
            subprocess.run([os.environ.get("CC", "cc"), *C_FLAGS, str(Path(tmp) / f"{name}.c"),
                            "-o", str(partial), "-lm"], check=True, capture_output=True)
            partial.replace(lib)
        lib.with_suffix(".build_s").write_text(f"{time.perf_counter() - t0:.1f}")
        marker.unlink(missing_ok=True)
    return ca.external(name, str(lib)), cached


def _wait_for_other_build(lib: Path, poll_s: float = 5.0) -> None:
    """If another live process is building this shared object, wait for it (minutes of C
    compiler are not to be spent twice)."""
    marker = lib.with_suffix(".building")
    while marker.exists() and not lib.exists():
        try:
            os.kill(int(marker.read_text()), 0)
        except (ValueError, ProcessLookupError, PermissionError):
            return  # a stale marker: build here
        time.sleep(poll_s)


def _build_seconds(lib: Path) -> float | None:
    """The seconds the cached shared object took to generate and compile, where recorded."""
    path = Path(lib).with_suffix(".build_s")
    return float(path.read_text()) if path.exists() else None
