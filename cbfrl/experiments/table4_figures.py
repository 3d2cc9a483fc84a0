"""The pictures of Table 4's test drives (:mod:`cbfrl.experiments.table4`): test cases with the
safety distance drawn, and one case as a GIF, the policy alone beside the same policy through the
QP (43) filter."""

from __future__ import annotations

import io
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from cbfrl import records
from cbfrl.envs import intersection

Array = jax.Array


class Drive(NamedTuple):
    """One test episode: its indices and, per step, what the pictures need."""

    indices: intersection.Indices
    p: Array
    """``[H, N+1, 2]`` positions (frozen after the episode ends)."""
    alive: Array
    """``[H]`` the step belongs to the episode."""


def _road(ax) -> None:
    for y in (-3.5, 3.5):
        ax.axhline(y, color="0.6", lw=0.8)
        ax.axvline(y, color="0.6", lw=0.8)
    ax.set_xlim(-30, 25)
    ax.set_ylim(-30, 30)
    ax.set_aspect("equal")


def trajectories(drive_: Drive, path: Path, title: str, n: int = 6) -> None:
    """Six test cases of one instance: the ego's path (blue), the others' (red), and at the
    moment of closest approach the safety distance D_s around the ego."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = intersection.Scenario()
    fig, axes = plt.subplots(2, 3, figsize=(11, 7.5))
    for ax in axes.flat[drive_.p.shape[1] :]:
        ax.set_visible(False)
    for k, ax in enumerate(axes.flat[: min(n, drive_.p.shape[1])]):
        p, alive = np.asarray(drive_.p[0, k]), np.asarray(drive_.alive[0, k])
        last = int(alive.sum())
        _road(ax)
        ax.plot(p[:last, 0, 0], p[:last, 0, 1], color="tab:blue", lw=2, label="ego")
        for i in range(1, p.shape[1]):
            ax.plot(p[:last, i, 0], p[:last, i, 1], color="tab:red", lw=1.2)
        d = np.linalg.norm(p[:last, 1:] - p[:last, :1], axis=-1).min(axis=1)
        t = int(np.argmin(d))
        ax.add_patch(plt.Circle(p[t, 0], sc.safe_distance, fill=False, color="tab:blue", ls="--"))
        ax.plot(*p[t, 1:].T, "o", color="tab:red", ms=4)
        ind = intersection.Indices(*(np.asarray(x)[0, k] for x in drive_.indices))
        outcome = "success" if ind.success else ("collision" if ind.collision else "timeout")
        ax.set_title(f"case {k}: {outcome}, min distance {ind.min_distance:.1f} m", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    records.write_atomic(path, buf.getvalue())


def episode_gif(plain: dict[str, Drive], filtered: dict[str, Drive], path: Path) -> None:
    """One test case side by side: Projected-PO's policy alone, and the same policy through the
    QP (43) filter (as trained). The case is the first noise-free one where the policy alone
    collides."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    sc = intersection.Scenario()
    coll = np.asarray(plain["none"].indices.collision[0])
    k = int(np.argmax(coll)) if coll.any() else 0
    runs = [(plain["none"], "policy alone"), (filtered["none"], "with the projection (43)")]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.8))
    artists = []
    for ax, (dr, name) in zip(axes, runs, strict=True):
        _road(ax)
        ind = intersection.Indices(*(np.asarray(x)[0, k] for x in dr.indices))
        outcome = "success" if ind.success else ("collision" if ind.collision else "timeout")
        ax.set_title(f"{name}: {outcome}", fontsize=10)
        ego = plt.Circle((0, 0), sc.safe_distance / 2, color="tab:blue")
        others = [plt.Circle((0, 0), sc.safe_distance / 2, color="tab:red") for _ in range(sc.n_others)]
        for c in (ego, *others):
            ax.add_patch(c)
        artists.append((dr, ego, others))

    def frame(t):
        for dr, ego, others in artists:
            p, alive = np.asarray(dr.p[0, k]), np.asarray(dr.alive[0, k])
            t_ = min(t, max(int(alive.sum()) - 1, 0))
            ego.center = tuple(p[t_, 0])
            for i, c in enumerate(others):
                c.center = tuple(p[t_, i + 1])
        return []

    anim = FuncAnimation(fig, frame, frames=range(0, sc.horizon, 2))
    tmp = path.with_suffix(".tmp.gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(tmp, writer=PillowWriter(fps=15))
    plt.close(fig)
    tmp.replace(path)
