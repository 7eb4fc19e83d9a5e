"""What every figure shares: the non-interactive backend and one way to label and save."""

from __future__ import annotations

import matplotlib

__all__ = ["finish"]

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def finish(fig, ax, path, xlabel, ylabel, title, legend=True):
    """Label, grid and save a single-axes figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if legend:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
