"""Checkpoints of a run: the whole carry as npz by tree path, the block keys, and a JSON header
with its own format and version; nothing is pickled, and every leaf is checked on load.

    runs/<name>/checkpoints/block-000012.npz     the carry after 12 blocks

:func:`save` writes one atomically (a temporary file, then a rename); :func:`load` reads one into
a template of the same structure (a fresh ``init``), refusing a leaf of another shape or dtype by
its name; :func:`latest` finds the newest readable one of a run directory.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console

from cbfrl import records

FORMAT = "cbfrl.checkpoint"
VERSION = 1
"""The checkpoint file's own version (a run directory's ``config.json`` has another)."""

_NAME = re.compile(r"block-(\d{6})\.npz$")


def _leaves(tree) -> dict[str, Any]:
    return {jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def save(path: Path, carry, keys, done: int) -> None:
    """The carry after ``done`` blocks and the block keys, atomically."""
    header = {"format": FORMAT, "version": VERSION, "blocks_done": done}
    arrays = {f"carry{name}": np.asarray(leaf) for name, leaf in _leaves(carry).items()}
    arrays["keys"] = np.asarray(jax.random.key_data(keys))
    arrays["header"] = np.array(json.dumps(header))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    records.write_atomic(path, buf.getvalue())


RENAMED = {
    ".envs['physics']": ".physics",
    ".envs['xpos']": ".xpos",
    ".envs['velocity']": ".velocity",
    ".envs['token']": ".physics",
    ".env['token']": ".physics",
}
"""Leaves that checkpoints written before the host drivers kept their envs' snapshots as one
mapping stored under another name (PO's MuJoCo and Gymnasium carries, DQN's Gymnasium carry):
such a checkpoint loads, its leaf read under the old name where the new one is absent."""


def load(path: Path, template) -> tuple[Any, np.ndarray, dict]:
    """``(carry, key data, header)`` from :func:`save`; the carry takes ``template``'s structure,
    and every leaf must match its shape and dtype (a leaf of :data:`RENAMED` may be stored under
    its earlier name)."""
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["header"]))
        if header.get("format") != FORMAT or header.get("version") != VERSION:
            raise ValueError(f"{path} is not a version-{VERSION} cbfrl checkpoint")
        leaves = []
        for name, like in _leaves(template).items():
            stored = name if f"carry{name}" in z or name not in RENAMED else RENAMED[name]
            if f"carry{stored}" not in z:
                raise ValueError(f"{path} lacks the carry leaf {name}: written by another config or version?")
            x = z[f"carry{stored}"]
            if x.shape != like.shape or x.dtype != like.dtype:
                raise ValueError(f"{path}: leaf {name} is {x.dtype}{x.shape}, the run needs {like.dtype}{like.shape}")
            leaves.append(x)
        keys = z["keys"]
    return jax.tree.unflatten(jax.tree.structure(template), leaves), keys, header


def listed(d: Path) -> list[Path]:
    """Run directory ``d``'s checkpoints, oldest first."""
    return sorted(p for p in (d / "checkpoints").glob("block-*.npz") if _NAME.search(p.name))


UNREADABLE = (zipfile.BadZipFile, EOFError, OSError, json.JSONDecodeError, KeyError)
"""What a truncated or corrupted checkpoint file raises when read (a mismatch of config or
version is a ValueError, and is not a reason to fall back to an older one)."""


def latest(d: Path, template, console: Console) -> tuple[Any, np.ndarray, dict] | None:
    """The newest readable checkpoint of run directory ``d``; an unreadable one is skipped with a
    warning (the run then resumes from the one before and recomputes the blocks in between)."""
    for path in reversed(listed(d)):
        try:
            return load(path, template)
        except UNREADABLE as e:
            console.print(f"{path}: unreadable ({type(e).__name__}: {e}); trying the one before", soft_wrap=True)
    return None
