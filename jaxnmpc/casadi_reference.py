"""The NMPC problem of `nmpc.py` written a second time, in CasADi symbolics, for IPOPT.

It is what a CasADi user would write, and an independent check of the JAX model: the dynamics
are not the closed-form terms of `dynamics.py` but the Lagrangian, derived here by CasADi's
algorithmic differentiation from the kinetic energy of the thin rods (docs/model.md):
M = d^2 T / d qd^2 and C qd + G = d(dT/dqd)/dq qd - dT/dq + dV/dq. Cost (5), the voltage box (7)
as variable bounds, the velocity box (8) and the optional clearance bound as constraints, with
exact first and second derivatives. Needs `pip install casadi` (the `bench` and `test` extras).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import casadi as ca
import numpy as np

from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams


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


def rk4(f: ca.Function, x, V, dt, substeps: int):
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x, V)
        k2 = f(x + 0.5 * h * k1, V)
        k3 = f(x + 0.5 * h * k2, V)
        k4 = f(x + h * k3, V)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _segment_point(a, b, c):
    ab, ac = b - a, c - a
    t = ca.fmin(ca.fmax(ca.dot(ac, ab) / ca.dot(ab, ab), 0.0), 1.0)
    e = ac - t * ab
    return ca.sqrt(ca.dot(e, e))


def _box_sdf(point, center, half, rot):
    local = rot.T @ (point - center)
    excess = ca.fabs(local) - half
    pos = ca.fmax(excess, 0.0)
    outside = ca.sqrt(ca.dot(pos, pos) + 1e-18)  # the 1e-9 m keeps the derivative finite
    inside = ca.fmin(ca.mmax(excess), 0.0)
    return outside + inside


GOLDEN_ITERATIONS = 32  # golden-section steps: bracket 0.618^32 = 2e-7 of the segment


def _segment_box(a, b, center, half, rot, iterations=GOLDEN_ITERATIONS):
    """Golden-section minimum of the box's signed distance along [a, b], as in geometry.py.
    The trial points are constants selected by comparisons, so the derivative is that of the
    distance at the (fixed) minimiser, as there."""
    ratio = 0.6180339887498949

    def f(s):
        return _box_sdf(a + s * (b - a), center, half, rot)

    lo, hi, x1, x2 = 0.0, 1.0, 1 - ratio, ratio
    f1, f2 = f(x1), f(x2)
    for _ in range(iterations):
        left = f1 < f2
        lo, hi = ca.if_else(left, lo, x1), ca.if_else(left, x2, hi)
        xn = ca.if_else(left, hi - ratio * (hi - lo), lo + ratio * (hi - lo))
        fn = f(xn)
        x1, x2 = ca.if_else(left, xn, x2), ca.if_else(left, x1, xn)
        f1, f2 = ca.if_else(left, fn, f2), ca.if_else(left, f1, fn)
    return ca.fmin(f(0.5 * (lo + hi)), ca.fmin(f(0.0), f(1.0)))


class Problem(NamedTuple):
    """One NMPC instance in NumPy float64."""

    x0: np.ndarray  # (8,)
    desired: np.ndarray  # (Np, 3)
    spheres: np.ndarray  # (Np, S, 3) predicted centres
    radius: np.ndarray  # (S,)
    box_center: np.ndarray  # (K, 3)
    box_half: np.ndarray  # (K, 3)
    box_rotation: np.ndarray  # (K, 3, 3)


class IpoptSolver:
    """The NLP built once for given shapes, solved for each problem's numbers (parameters)."""

    def __init__(self, config: NMPCConfig, params: ArmParams, S: int, K: int,
                 tol: float = 1e-8, max_iter: int = 200):
        t0 = time.perf_counter()
        Np, Nc = config.Np, config.Nc
        self.Np, self.Nc, self.S, self.K = Np, Nc, S, K
        f = state_derivative(params)
        U = ca.SX.sym("U", 4 * Nc)
        x0, des = ca.SX.sym("x0", 8), ca.SX.sym("desired", 3 * Np)
        sph, rad = ca.SX.sym("spheres", 3 * Np * S), ca.SX.sym("radius", S)
        bc, bh, br = ca.SX.sym("box_c", 3 * K), ca.SX.sym("box_h", 3 * K), ca.SX.sym("box_R", 9 * K)
        c = {k: float(np.asarray(getattr(config, k))) for k in (
            "T", "Q", "R", "dp_min", "dp_max", "do_min", "do_max", "d_safe", "move_weight",
            "terminal_weight", "clearance_temperature", "dp_smoothing", "clearance_constraint")}
        radii = _np(params.radii)
        x, J, g, lbg, ubg = x0, 0, [], [], []
        qd_lo, qd_hi = _np(config.qd_min), _np(config.qd_max)
        for j in range(Np):
            v = U[4 * min(j, Nc - 1): 4 * min(j, Nc - 1) + 4]
            x = rk4(f, x, v, c["T"], config.substeps)
            pts = joint_positions(params, x[:4])
            e = pts[3] - des[3 * j: 3 * j + 3]
            eps = c["dp_smoothing"]
            dp = ca.sqrt(ca.dot(e, e) + eps**2) - eps
            d = []
            for link in range(1, 4):
                a, b = pts[link - 1], pts[link]
                for s in range(S):
                    centre = sph[3 * (j * S + s): 3 * (j * S + s) + 3]
                    d.append(_segment_point(a, b, centre) - radii[link] - rad[s])
                for k in range(K):
                    rot = ca.reshape(br[9 * k: 9 * k + 9], 3, 3).T  # row-major in
                    d.append(_segment_box(a, b, bc[3 * k: 3 * k + 3], bh[3 * k: 3 * k + 3], rot)
                             - radii[link])
            tau = c["clearance_temperature"]
            dd = ca.vertcat(*d)
            dmin = ca.mmin(dd)  # shifted log-sum-exp: the same soft-min, no underflow
            do = dmin - tau * ca.log(ca.sum1(ca.exp(-(dd - dmin) / tau)))
            track = (ca.exp(dp) - np.exp(c["dp_min"])) / (np.exp(c["dp_max"]) - np.exp(c["dp_min"]))
            avoid = (ca.exp(-do) - np.exp(-c["do_max"])) / (np.exp(-c["do_min"])
                                                             - np.exp(-c["do_max"]))
            J += c["Q"] * track + c["R"] * avoid
            if j == Np - 1:
                J += c["terminal_weight"] * track
            g.append(x[4:])
            lbg += list(qd_lo)
            ubg += list(qd_hi)
            if c["clearance_constraint"] > 0:
                g.append(do)
                lbg.append(c["d_safe"])
                ubg.append(np.inf)
        for j in range(1, Nc):
            dU = (U[4 * j: 4 * j + 4] - U[4 * j - 4: 4 * j]) / 24.0
            J += c["move_weight"] * ca.dot(dU, dU)
        p = ca.vertcat(x0, des, sph, rad, bc, bh, br)
        nlp = {"x": U, "p": p, "f": J, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": tol, "ipopt.max_iter": max_iter}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self.cost = ca.Function("cost", [U, p], [J])
        self.lbx = np.tile(_np(config.v_min), Nc)
        self.ubx = np.tile(_np(config.v_max), Nc)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.build_s = time.perf_counter() - t0

    def parameters(self, pr: Problem) -> np.ndarray:
        return np.concatenate([pr.x0, pr.desired.ravel(), pr.spheres.ravel(), pr.radius,
                               pr.box_center.ravel(), pr.box_half.ravel(),
                               pr.box_rotation.ravel()])

    def solve(self, pr: Problem, U0: np.ndarray) -> tuple[np.ndarray, dict]:
        """(U (Nc, 4), {"success", "iterations", "status"}) warm-started at U0."""
        out = self.solver(x0=np.ravel(U0), p=self.parameters(pr), lbx=self.lbx, ubx=self.ubx,
                          lbg=self.lbg, ubg=self.ubg)
        st = self.solver.stats()
        return (np.asarray(out["x"]).reshape(self.Nc, 4),
                {"success": bool(st["success"]), "iterations": int(st["iter_count"]),
                 "status": st["return_status"]})

    def objective(self, pr: Problem, U: np.ndarray) -> float:
        return float(self.cost(np.ravel(U), self.parameters(pr)))
