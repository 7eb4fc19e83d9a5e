"""The paper's figures (Figs. 4-16): a closed-loop run from its Trace, its animation, and the
predictor study."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from PIL import Image

from jaxnmpc.kinematics import link_segments
from jaxnmpc.plotting.style import finish

__all__ = ["animate", "avoidance", "coordinates", "GIF_COLORS", "joints", "manipulability",
           "predictions", "predictor_accuracy", "scene", "tip_paths", "tracking", "training_time"]

GIF_COLORS = 64  # palette of each animation frame: lines and markers on white


def _np(x):
    return np.asarray(x)


def _cube_edges(box):
    c, h, R = _np(box.center), _np(box.half_extents), _np(box.rotation)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    corners = corners @ R.T + c
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8)
             if bin(i ^ j).count("1") == 1]
    return [corners[[i, j]] for i, j in edges]


def _sphere_wire(ax, center, radius, **kw):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    ax.plot_wireframe(center[0] + radius * np.cos(u) * np.sin(v),
                      center[1] + radius * np.sin(u) * np.sin(v),
                      center[2] + radius * np.cos(v), linewidth=0.4, **kw)


def _arm(ax, params, q, **kw):
    a, b = link_segments(params, q)
    a, b = _np(a), _np(b)
    pts = np.concatenate([a[:1], b])
    return ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", markersize=3, **kw)[0]


def _boxes(scenario):
    mask = _np(scenario.obstacles.box_mask)
    out = []
    for i in np.flatnonzero(mask):
        out.append(type(scenario.obstacles.boxes).stacked(_np(scenario.obstacles.boxes.center)[i],
                                                _np(scenario.obstacles.boxes.half_extents)[i],
                                                _np(scenario.obstacles.boxes.rotation)[i]))
    return out


def _axes3d(fig, pos=111):
    ax = fig.add_subplot(pos, projection="3d")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    return ax


def scene(path, scenario, trace, params, title):
    """Figs. 4 / 10 / 16: the scene, the desired and actual paths, the arm at a few instants."""
    fig = plt.figure(figsize=(7, 6))
    ax = _axes3d(fig)
    K = trace.t.shape[0]
    des = _np(scenario.desired)[:K]
    ax.plot(*des.T, "k--", label="desired" if scenario.mode == "path" else "target")
    ax.plot(*_np(trace.tip).T, "b-", label="end-effector")
    live = np.flatnonzero(_np(scenario.obstacles.sphere_mask))
    for i in live:
        ax.plot(*_np(trace.spheres)[:, i].T, "r:", label="sphere centre")
        _sphere_wire(ax, _np(trace.spheres)[K // 2, i],
                     float(_np(scenario.obstacles.spheres.radius)[i]), color="r", alpha=0.5)
    for box in _boxes(scenario):
        for e in _cube_edges(box):
            ax.plot(*e.T, "g-", linewidth=1)
    for k in np.linspace(0, K - 1, 4).astype(int):
        _arm(ax, params, trace.q[k], color="0.4", alpha=0.3 + 0.7 * k / K)
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def coordinates(path, t, xyz, title, label="position"):
    """Figs. 5 / 11: coordinates of a moving object over time."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i, name in enumerate("xyz"):
        ax.plot(t, xyz[:, i], label=f"{name}")
    finish(fig, ax, path, "t [s]", f"{label} [m]", title)


def tracking(path, trace, title):
    """Figs. 6 / 12: desired and actual coordinates, and the tracking error."""
    t = _np(trace.t)
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for i, name in enumerate("xyz"):
        axes[0].plot(t, _np(trace.desired)[:, i], "--", color=f"C{i}", label=f"{name} desired")
        axes[0].plot(t, _np(trace.tip)[:, i], "-", color=f"C{i}", label=f"{name} actual")
    axes[0].set_ylabel("position [m]")
    axes[0].legend(ncol=3, fontsize=8)
    axes[1].semilogy(t, np.maximum(_np(trace.tracking_error), 1e-6))
    axes[1].set_ylabel("tracking error D_p [m]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def avoidance(path, trace, d_safe, title):
    """Fig. 7: clearance to the obstacles over time, with zero and the safety distance."""
    t = _np(trace.t)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, _np(trace.clearance), label="true clearance D_o")
    ax.axhline(0.0, color="r", linewidth=1, label="contact")
    ax.axhline(d_safe, color="orange", linestyle="--", linewidth=1, label="d_safe")
    finish(fig, ax, path, "t [s]", "clearance [m]", title)


def predictions(path, trace, scenario, obj, title, steps=(4, 40)):
    """Fig. 8: the predictor's horizon at two instants against the truth, and the max error."""
    t = _np(trace.t)
    T = scenario.T  # not t[1] - t[0]: a one-step run has a single instant
    S = _np(scenario.obstacles.spheres.radius).shape[0]
    pred_paths = _np(trace.predicted_spheres)[:, obj] if obj < S else _np(trace.predicted_target)
    truth = _np(scenario.obstacles.spheres.center)[:, obj] if obj < S else _np(scenario.desired)
    Np = pred_paths.shape[1]
    K = pred_paths.shape[0]
    steps = tuple(min(k, K - 1) for k in steps)  # a short run shows its last instant
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, k in zip(axes[:2], steps, strict=True):
        tk = (k + 1 + np.arange(Np)) * T
        for i, name in enumerate("xyz"):
            ax.plot(tk, truth[k + 1: k + 1 + Np, i], "-", color=f"C{i}", label=f"{name} true")
            ax.plot(tk, pred_paths[k, :, i], "o--", color=f"C{i}", label=f"{name} NN")
        ax.set_title(f"prediction at k = {k}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("position [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[2].semilogy(t, np.maximum(_np(trace.horizon_error)[:, obj], 1e-7))
    axes[2].set_xlabel("t [s]")
    axes[2].set_ylabel("max error over horizon [m]")
    axes[2].set_title("NN horizon error")
    axes[2].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def joints(path, trace, config, title):
    """Figs. 13-15: joint positions, velocities and voltages, with the bounds."""
    t = _np(trace.t)
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for i in range(4):
        axes[0].plot(t, _np(trace.q)[:, i], label=f"joint {i + 1}")
        axes[1].plot(t, _np(trace.qd)[:, i], label=f"joint {i + 1}")
        axes[2].step(t, _np(trace.V)[:, i], where="post", label=f"motor {i + 1}")
    axes[0].set_ylabel("q [rad]")
    axes[1].set_ylabel("qd [rad/s]")
    axes[2].set_ylabel("V [V]")
    vmax = float(np.max(_np(config.v_max)))
    axes[2].axhline(vmax, color="r", linewidth=0.8)
    axes[2].axhline(-vmax, color="r", linewidth=0.8)
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def manipulability(path, trace, title):
    t = _np(trace.t)
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, _np(trace.manipulability))
    finish(fig, ax, path, "t [s]", "sqrt(det(J J^T)) [m^3]", title, legend=False)


def training_time(path, times_ms, labels, title):
    """Fig. 9: predictor training time per sample against the sampling period."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for ms, label in zip(times_ms, labels, strict=True):
        ax.plot(np.arange(len(ms)), ms, label=label)
    ax.axhline(500.0, color="r", linewidth=1, label="sampling period T = 500 ms")
    ax.set_yscale("log")
    finish(fig, ax, path, "sample k", "training time per sample [ms]", title)


def predictor_accuracy(path, truth, preds, errs, horizon, T, title):
    """Fig. 8: the NN's predictions at k = 4 and 40 against the truth, and every predictor's
    maximum error over the horizon per sample.

    truth: (K, 3) the motion; preds: {name: (steps, horizon, 3)} with an "NN (increment
    scaling)" entry; errs: {name: (steps,)} [m]; T: sampling period [s].
    """
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    nn = "NN (increment scaling)"
    steps = len(preds[nn])
    for ax, k in zip(axes[:2], (min(4, steps - 1), min(40, steps - 1)), strict=True):
        tk = (k + 1 + np.arange(horizon)) * T
        for i, name in enumerate("xyz"):
            ax.plot(tk, truth[k + 1:k + 1 + horizon, i], "-", color=f"C{i}", label=f"{name} true")
            ax.plot(tk, preds[nn][k, :, i], "o--", color=f"C{i}", label=f"{name} NN")
        ax.set_title(f"NN prediction at k = {k}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("position [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    for name, e in errs.items():
        axes[2].semilogy(np.arange(len(e)), np.maximum(e, 1e-7), label=name)
    axes[2].set_xlabel("sample k")
    axes[2].set_ylabel("max error over the horizon [m]")
    axes[2].legend(fontsize=7)
    axes[2].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def animate(path: Path, scenario, trace, params, title, every: int = 2, fps: int = 10):
    """A 3-D animation of the run: the arm, the obstacles, the path and the predicted obstacles."""
    fig = plt.figure(figsize=(6, 5))
    ax = _axes3d(fig)
    K = trace.t.shape[0]
    ax.plot(*_np(scenario.desired)[:K].T, "k--", linewidth=0.8)
    for box in _boxes(scenario):
        for e in _cube_edges(box):
            ax.plot(*e.T, "g-", linewidth=1)
    tip_line, = ax.plot([], [], [], "b-", linewidth=1)
    arm_line, = ax.plot([], [], [], "-o", color="0.2", linewidth=3, markersize=3)
    live = np.flatnonzero(_np(scenario.obstacles.sphere_mask))
    sph = [ax.plot([], [], [], "ro", markersize=12, alpha=0.6)[0] for _ in live]
    prd = [ax.plot([], [], [], "r.", markersize=3)[0] for _ in live]
    ax.set_xlim(-0.2, 1.0)
    ax.set_ylim(-0.5, 0.9)
    ax.set_zlim(-0.6, 0.8)
    title_text = ax.set_title(title)

    def draw(k):
        a, b = link_segments(params, trace.q[k])
        pts = np.concatenate([_np(a)[:1], _np(b)])
        arm_line.set_data_3d(pts[:, 0], pts[:, 1], pts[:, 2])
        tip = _np(trace.tip)[: k + 1]
        tip_line.set_data_3d(tip[:, 0], tip[:, 1], tip[:, 2])
        for j, i in enumerate(live):
            c = _np(trace.spheres)[k, i]
            sph[j].set_data_3d([c[0]], [c[1]], [c[2]])
            p = _np(trace.predicted_spheres)[k, i]
            prd[j].set_data_3d(p[:, 0], p[:, 1], p[:, 2])
        title_text.set_text(f"{title}  t = {float(trace.t[k]):.1f} s")
        return [arm_line, tip_line, *sph, *prd, title_text]

    # Frames drawn once each and handed to Pillow: matplotlib's animation writers draw every
    # frame twice (once to show it, once to save it), and the 3-D axes are most of the cost.
    frames = []
    for k in range(0, K, every):
        draw(k)
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB")
                      .quantize(colors=GIF_COLORS))
    plt.close(fig)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=1000 // fps, loop=0)


def tip_paths(path, scenario, tips: dict, title):
    """The end-effector's path of several runs of one scene over each other (the oracle
    ladder's rungs), with the desired path (or target) and the spheres' centres."""
    fig = plt.figure(figsize=(7, 6))
    ax = _axes3d(fig)
    K = max(np.shape(t)[0] for t in tips.values())
    ax.plot(*_np(scenario.desired)[:K].T, "k--",
            label="desired" if scenario.mode == "path" else "target")
    for i in np.flatnonzero(_np(scenario.obstacles.sphere_mask)):
        ax.plot(*_np(scenario.obstacles.spheres.center)[:K, i].T, "r:", linewidth=1,
                label="sphere centre" if i == 0 else None)
    for name, tip in tips.items():
        ax.plot(*_np(tip).T, "-", linewidth=1.2, label=name)
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
