"""Figures from run results: learning curves with bands over seeds (± std or the mean's 95 % interval)."""

from __future__ import annotations

import io
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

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
    panels: Mapping[str, Curves],
    path: Path,
    *,
    xlabel: str,
    ylabel: str | Mapping[str, str],
    title: str | None = None,
    band: Literal["std", "ci95"] = "std",
    columns: int | None = None,
    references: Mapping[str, Mapping[str, float]] | None = None,
) -> None:
    """One panel per entry of ``panels``; each curve is the mean over seeds with a band: ±1 std
    (``band="std"``) or the 95 % interval of the mean, ``t_{n−1} s / √n`` (``"ci95"``; none for
    one seed). ``columns``: panels per row (all in one row when None). ``references``: per panel
    name, labelled levels drawn as dashed horizontal lines (a task's floor, say).

    ``ylabel``: one label for the row, or one per panel name. Written as PNG, atomically.
    """
    if not panels:
        raise ValueError("panels must name at least one panel")
    if band not in ("std", "ci95"):
        raise ValueError(f"band must be 'std' or 'ci95', got {band!r}")
    if columns is not None and columns < 1:
        raise ValueError(f"columns must be ≥ 1, got {columns}")
    if references is not None and not set(references) <= set(panels):
        raise ValueError(f"references name panels that are not drawn: {sorted(set(references) - set(panels))}")
    plt = _import_pyplot()
    ncols = len(panels) if columns is None else min(columns, len(panels))
    nrows = -(-len(panels) // ncols)
    fig, grid = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.4 * nrows), squeeze=False)
    axes = grid.ravel()
    for ax, (name, curves) in zip(axes, panels.items(), strict=False):
        for label, (x, y) in curves.items():
            y = np.asarray(y, dtype=float)
            mean, half = y.mean(axis=0), _half_band(y, band)
            (line,) = ax.plot(x, mean, label=label, lw=1.6)
            ax.fill_between(x, mean - half, mean + half, color=line.get_color(), alpha=0.2, lw=0)
        for label, level in (references or {}).get(name, {}).items():
            ax.axhline(level, color="0.4", ls="--", lw=1.0)
            ax.text(0.01, level, label, transform=ax.get_yaxis_transform(), color="0.3", fontsize=7, va="bottom")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        if not isinstance(ylabel, str):
            ax.set_ylabel(ylabel[name])
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    if isinstance(ylabel, str):
        grid[0][0].set_ylabel(ylabel)
    grid[0][ncols - 1].legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    write_atomic(Path(path), buf.getvalue())


def _half_band(y: np.ndarray, band: str) -> np.ndarray:
    """Half the band's width at each x of the curves ``y: (seeds, x)``."""
    if band == "std":
        return y.std(axis=0)
    n = y.shape[0]
    if n < 2:
        return np.zeros(y.shape[1:])
    from scipy import stats  # imported here: it is slow to import, and most figures draw no such band

    return stats.t.ppf(0.975, n - 1) * y.std(axis=0, ddof=1) / np.sqrt(n)
