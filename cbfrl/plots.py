"""Figures from run results: learning curves with mean ± std bands, one panel per task."""

from __future__ import annotations

import io
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cbfrl.records import write_atomic

Curves = Mapping[str, tuple[Sequence[float], np.ndarray]]
"""label → (x [T], y [seeds, T])."""


def _import_pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def preload() -> None:
    """Import matplotlib (about a second of Python) in a background thread, for a command that
    draws its figure at the end: the import overlaps with the jitted work, which runs outside
    Python's lock. :func:`learning_curves` waits for it (Python's import lock)."""
    threading.Thread(target=_import_pyplot, name="cbfrl-preload-matplotlib", daemon=True).start()


def learning_curves(
    panels: Mapping[str, Curves], path: Path, *, xlabel: str, ylabel: str | Mapping[str, str], title: str | None = None
) -> None:
    """One panel per entry of ``panels``; each curve is the mean over seeds with a ±1 std band.

    ``ylabel``: one label for the row, or one per panel name. Written as PNG, atomically.
    """
    plt = _import_pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (name, curves) in zip(axes[0], panels.items(), strict=True):
        for label, (x, y) in curves.items():
            y = np.asarray(y, dtype=float)
            mean, std = y.mean(axis=0), y.std(axis=0)
            (line,) = ax.plot(x, mean, label=label, lw=1.6)
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        if not isinstance(ylabel, str):
            ax.set_ylabel(ylabel[name])
    if isinstance(ylabel, str):
        axes[0][0].set_ylabel(ylabel)
    axes[0][-1].legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    write_atomic(Path(path), buf.getvalue())
