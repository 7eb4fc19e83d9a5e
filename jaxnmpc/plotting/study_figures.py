"""Figures of the studies: sweeps, sensitivities, tuning, Monte-Carlo runs, the benchmark."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from jaxnmpc.plotting.style import finish

__all__ = ["benchmark", "clearance_runs", "distribution", "elasticities", "error_estimate",
           "heatmap", "horizons", "pareto", "tuning"]


def _values(rows, key, scale=1.0) -> np.ndarray:
    """A column of table rows as floats, NaN where the row has none (None: an empty window)."""
    return np.array([np.nan if r.get(key) is None else r[key] * scale for r in rows], float)


def _note(ax, text, y=0.5):
    """Say on the axes why there is nothing (or less) to draw (a run too short for the
    metric's window, or no finite value), instead of failing to draw it."""
    ax.text(0.5, y, text, transform=ax.transAxes, ha="center", va="center", fontsize=9,
            color="0.3", wrap=True)


def heatmap(path, rows, x, y, value, title, scale=1.0, unit=""):
    """A grid-sweep metric over two axes (log-spaced values shown as labels)."""
    xs, ys = sorted({r[x] for r in rows}), sorted({r[y] for r in rows})
    grid = np.full((len(ys), len(xs)), np.nan)
    for r, v in zip(rows, _values(rows, value, scale), strict=True):
        grid[ys.index(r[y]), xs.index(r[x])] = v
    fig, ax = plt.subplots(figsize=(5.6, 4.4))
    ax.set_xticks(range(len(xs)), [f"{v:.3g}" for v in xs], rotation=45)
    ax.set_yticks(range(len(ys)), [f"{v:.3g}" for v in ys])
    if np.isfinite(grid).any():
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        for (i, j), v in np.ndenumerate(grid):
            ax.text(j, i, f"{v:.3g}" if np.isfinite(v) else "n/a", ha="center", va="center",
                    fontsize=6, color="w" if np.isfinite(v) else "k")
        fig.colorbar(im, ax=ax, label=f"{value} {unit}".strip())
    else:
        ax.set_xlim(-0.5, len(xs) - 0.5)
        ax.set_ylim(-0.5, len(ys) - 0.5)
        _note(ax, f"{value}: no value at any point\n(the run is shorter than its window)")
    finish(fig, ax, path, x, y, title, legend=False)


def pareto(path, rows, front, title):
    """Tracking error against minimum clearance for every grid point, the front highlighted."""
    e = _values(rows, "rms_tracking_error_m", 1e3)
    c = _values(rows, "min_clearance_m", 1e3)
    front = np.asarray(front, int)
    front = front[np.isfinite(e[front]) & np.isfinite(c[front])]
    fig, ax = plt.subplots(figsize=(5.6, 4.2))
    ok = np.isfinite(e) & np.isfinite(c)
    if ok.any():
        ax.scatter(e[ok], c[ok], s=14, color="0.6", label="grid points")
        ax.plot(e[front], c[front], "o-", color="C3", label="Pareto front")
        ax.axhline(0.0, color="k", linewidth=0.8)
    else:
        _note(ax, "no point has both figures\n(run shorter than the transient, or non-finite)")
    finish(fig, ax, path, "RMS tracking error after the transient [mm]",
            "minimum true clearance [mm]", title, legend=bool(ok.any()))


def horizons(path, rows, title):
    """Tracking error, clearance and time per step against N_p, one line per N_c."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for Nc in sorted({r["Nc"] for r in rows}):
        sel = sorted((r for r in rows if r["Nc"] == Nc), key=lambda r: r["Np"])
        Np = [r["Np"] for r in sel]
        for ax, key, scale in zip(axes, ("rms_tracking_error_m", "min_clearance_m",
                                         "ms_per_step"), (1e3, 1e3, 1.0), strict=True):
            ax.plot(Np, _values(sel, key, scale), "o-", label=f"Nc={Nc}")
    for ax, key, ylabel in zip(axes, ("rms_tracking_error_m", "min_clearance_m", "ms_per_step"),
                               ("RMS tracking error [mm]", "min clearance [mm]",
                                "run time per scenario-step [ms]"), strict=True):
        ax.set_xlabel("N_p")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if np.isfinite(_values(rows, key)).any():
            ax.legend(fontsize=7)
        else:
            _note(ax, f"{key}: no value\n(the run is shorter than its window)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def elasticities(path, rows, title, top=20):
    """The largest elasticities d log J / d log p as horizontal bars."""
    rows = sorted((r for r in rows if r["elasticity"] is not None),
                  key=lambda r: -abs(r["elasticity"]))[:top][::-1]
    fig, ax = plt.subplots(figsize=(6.4, 0.28 * len(rows) + 1.2))
    ax.barh([r["parameter"] for r in rows], [r["elasticity"] for r in rows],
            color=["C3" if r["elasticity"] > 0 else "C0" for r in rows])
    ax.tick_params(axis="y", labelsize=7)
    finish(fig, ax, path, "elasticity d log J / d log p", "", title, legend=False)


def tuning(path, history, title):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = [h["step"] for h in history]
    axes[0].plot(steps, [h["train"] for h in history], "o-")
    axes[0].set_ylabel("mean training objective [m]")
    axes[1].semilogy(steps, [h["Q"] for h in history], "o-", label="Q")
    axes[1].semilogy(steps, [h["R"] for h in history], "s-", label="R")
    axes[1].legend(fontsize=8)
    axes[1].set_ylabel("weight")
    for ax in axes:
        ax.set_xlabel("Adam step")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def distribution(path, values, xlabel, title, bins=30):
    """A histogram of the finite values (None and NaN: a scene whose run does not reach the
    metric's window), with the count left out said on the figure."""
    v = np.array([np.nan if x is None else x for x in np.ravel(np.asarray(values, object))],
                 float)
    ok = np.isfinite(v)
    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    if ok.any():
        ax.hist(v[ok], bins=bins, color="C0", alpha=0.8)
    if not ok.all():
        _note(ax, f"{np.sum(~ok)} of {v.size} scenes without a value\n"
                  "(run shorter than the metric's window, or non-finite)",
              y=0.85 if ok.any() else 0.5)
    finish(fig, ax, path, xlabel, "scenes", title, legend=False)


def benchmark(out: Path, res: dict) -> None:
    """results/solvers.png: jaxnmpc's time per solve against batch size (log-log) with each peer
    as a horizontal line (closed-loop problems, warm), and the distribution of cost gaps to the
    best answer."""
    if "compare" not in res:
        return
    c = res["compare"]
    s = c["closed_loop"]["summary"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    rows = c.get("amortised", {})
    B = [1] + [int(b) for b in rows]
    t = [s["jaxnmpc/warm"]["median_s"]] + [r["per_solve_s"] for r in rows.values()]
    axes[0].loglog(B, np.array(t) * 1e3, "o-", color="C0", label="jaxnmpc (amortised)")
    styles = ["--", ":", "-.", (0, (5, 1)), (0, (1, 1)), (0, (3, 1, 1, 1))]
    peers = [k for k in c["peers"] if k != "jaxnmpc"]
    for i, key in enumerate(peers):
        axes[0].axhline(s[f"{key}/warm"]["median_s"] * 1e3, linestyle=styles[i % len(styles)],
                        color=f"C{i + 1}", label=c["peers"][key]["label"])
    axes[0].set_xlabel("batch size B")
    axes[0].set_ylabel("time per solve [ms]")
    axes[0].legend(fontsize=7)
    axes[0].grid(alpha=0.3, which="both")
    cost = c["closed_loop"]["per_problem"]["cost"]
    n = max(len(v) for v in cost.values())
    best = np.full(n, np.inf)
    for v in cost.values():
        best[:len(v)] = np.minimum(best[:len(v)], v)
    for k, v in cost.items():
        gap = np.maximum(np.array(v) / best[:len(v)] - 1, 1e-9)
        axes[1].hist(np.log10(gap), bins=30, alpha=0.5, label=k)
    axes[1].set_xlabel("log10 (cost / best - 1), closed-loop problems")
    axes[1].set_ylabel("problems")
    axes[1].legend(fontsize=6)
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "results" / "solvers.png", dpi=110)
    plt.close(fig)


def error_estimate(path, t, estimate, actual, leads, title):
    """The predictor's error estimate e_j against the error its forecast then had, one panel per
    lead time j: estimate and actual (K, L) [m], row k the forecast made at t_k (actual: its
    error j samples later; NaN where the run ends first)."""
    fig, axes = plt.subplots(len(leads), 1, figsize=(7, 2.6 * len(leads)), sharex=True,
                             squeeze=False)
    for ax, j in zip(axes[:, 0], leads, strict=True):
        ax.plot(t, 1e3 * np.asarray(actual)[:, j - 1], color="C0", linewidth=1,
                label=f"true error of the {j}-step prediction")
        ax.plot(t, 1e3 * np.asarray(estimate)[:, j - 1], color="C3", drawstyle="steps-post",
                label=f"estimate e_{j} (max of the recent scored errors)")
        ax.set_ylabel("[mm]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def clearance_runs(path, scenes, d_safe, title):
    """True clearance of several runs of each scene, one panel per scene:
    scenes {scene: {run label: (t (K,), clearance (K,))}} [m], with d_safe marked."""
    fig, axes = plt.subplots(len(scenes), 1, figsize=(7, 3.2 * len(scenes)), squeeze=False)
    for ax, (name, lines) in zip(axes[:, 0], scenes.items(), strict=True):
        for i, (label, (t, c)) in enumerate(lines.items()):
            ax.plot(np.asarray(t), 1e3 * np.asarray(c), color=f"C{i}", linewidth=1, label=label)
        ax.axhline(1e3 * d_safe, color="orange", linestyle="--", linewidth=1, label="d_safe")
        ax.set_ylabel("true clearance [mm]")
        ax.set_title(f"{title}: {name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
