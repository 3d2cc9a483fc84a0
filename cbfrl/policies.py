"""Trained policies as data: ``policy.npz`` in every run, and :func:`load_policy`.

A run directory keeps, beside its checkpoints, the deterministic policy of its last checkpoint:

    runs/<name>/policy.npz    the networks' arrays by name, and a JSON header (no pickle)

A :class:`Policy` is a small MLP (or two) on a fixed map of the observation, nothing else, so it
loads without the algorithm or the task and computes in numpy: ``load_policy(run)(obs) → action``.

* ``argmax`` (DQN, tabular Q-learning): the action of largest Q⁰(o'), o' the observation as the
  network saw it (DQN's ``obs_box`` map; a Q-table is the one-layer network of a one-hot state);
* ``mean`` (the policy-optimization variants): the mean input μθ(o') plus, for Guided-PO, the
  compensator φ(o') of eq (32), clipped to the input box; o' the running normalisation frozen at
  the checkpoint.

That is the policy *before* the safety filter; :mod:`cbfrl.evaluate` (``cbfrl eval``) runs it
with the filter the run deploys.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cbfrl import records
from cbfrl.checks import check_literals

POLICY_FORMAT = "cbfrl.policy"
VERSION = 1
Net = list[dict[str, np.ndarray]]


@dataclass(frozen=True)
class Policy:
    """A deterministic policy ``obs → action`` as arrays (see the module docstring)."""

    kind: Literal["argmax", "mean"]
    net: Net
    """The Q-network (``argmax``) or the mean network (``mean``): layers of ``w`` (in, out) and
    ``b`` (out,), ReLU between them."""
    shift: np.ndarray
    scale: np.ndarray
    """The network sees ``clip((obs − shift) / scale, −clip, clip)``."""
    clip: float = np.inf
    guide: Net | None = None
    """Guided-PO's compensator φ, on the same observation map."""
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    """``mean``: the input box."""
    info: dict[str, Any] = field(default_factory=dict)
    """Where it came from (algo, env, variant, seed, step) and how the run filters
    (``filter``: whether it deploys the filter; ``margin``, ``refine``)."""

    def __post_init__(self):
        check_literals(self)
        if not self.net or any(set(layer) != {"w", "b"} for layer in self.net):
            raise ValueError("net must be a non-empty list of layers {'w', 'b'}")
        if self.kind == "mean" and (self.low is None or self.high is None):
            raise ValueError("a 'mean' policy needs its input box low, high")

    @property
    def obs_dim(self) -> int:
        return int(self.net[0]["w"].shape[0])

    def scores(self, obs: np.ndarray) -> np.ndarray:
        """Q-values (``argmax``) or the unclipped proposal μθ + φ (``mean``), batched over leading axes."""
        obs = np.asarray(obs, np.float32)
        if obs.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"obs must have shape (..., {self.obs_dim}), got {obs.shape}")
        x = np.clip((obs - self.shift) / self.scale, -self.clip, self.clip).astype(np.float32)
        out = _mlp(self.net, x)
        return out + _mlp(self.guide, x) if self.guide else out

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray | int, None]:
        """Stable-Baselines3's call: ``(action, None)`` (no recurrent state), batched like
        :meth:`__call__`. The policy is the trained one's deterministic part, so
        ``deterministic=False`` is refused; the filter is not applied here (``SafetyFilter`` or
        ``cbfrl eval`` put it between the policy and the env)."""
        if not deterministic:
            raise ValueError(
                "a cbfrl Policy is deterministic (the mean input or the greedy action): use deterministic=True"
            )
        if state is not None:
            raise ValueError("a cbfrl Policy has no recurrent state: pass state=None")
        return self(observation), None

    def __call__(self, obs: np.ndarray) -> np.ndarray | int:
        """The action at ``obs`` ``(obs_dim,)`` (an int, or a float32 input) or at a batch ``(n, obs_dim)``."""
        s = self.scores(obs)
        if self.kind == "argmax":
            a = np.argmax(s, axis=-1)
            return int(a) if a.ndim == 0 else a
        return np.clip(s, self.low, self.high).astype(np.float32)


def _mlp(net: Net, x: np.ndarray) -> np.ndarray:
    for layer in net[:-1]:
        x = np.maximum(x @ layer["w"] + layer["b"], 0)
    return x @ net[-1]["w"] + net[-1]["b"]


def host_net(params) -> Net:
    """A network's parameters (:mod:`cbfrl.nets`) as numpy float32 layers."""
    return [{"w": np.asarray(p["w"], np.float32), "b": np.asarray(p["b"], np.float32)} for p in params]


# ----------------------------------------------------------------------------------------------
# policy.npz


def save_policy(path: Path | str, policy: Policy) -> None:
    """Write ``policy`` to ``path`` (npz of arrays plus a JSON header; atomic)."""
    arrays = {"shift": policy.shift, "scale": policy.scale}
    for name, net in (("net", policy.net), ("guide", policy.guide or [])):
        for i, layer in enumerate(net):
            arrays[f"{name}/{i}/w"], arrays[f"{name}/{i}/b"] = layer["w"], layer["b"]
    if policy.low is not None and policy.high is not None:
        arrays["low"], arrays["high"] = policy.low, policy.high
    header = {
        "format": POLICY_FORMAT,
        "version": VERSION,
        "kind": policy.kind,
        "clip": None if np.isinf(policy.clip) else float(policy.clip),
        "layers": len(policy.net),
        "guide_layers": len(policy.guide or []),
        "info": policy.info,
    }
    arrays["header"] = np.array(json.dumps(header))
    buf = io.BytesIO()
    # (numpy's stub types **arrays as its keyword options)
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
    records.write_atomic(Path(path), buf.getvalue())


def load_policy(path: Path | str) -> Policy:
    """The policy of a run directory (its ``policy.npz``) or of a ``policy.npz`` file."""
    path = Path(path)
    file = path / "policy.npz" if path.is_dir() else path
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such run directory or policy file")
    if not file.exists():
        raise FileNotFoundError(f"{path} has no policy.npz (a run writes it with its first checkpoint)")
    try:
        with np.load(file, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            if header.get("format") != POLICY_FORMAT:
                raise ValueError(f"{file} is not a cbfrl policy")
            if header.get("version") != VERSION:
                raise ValueError(f"{file} has version {header.get('version')}, this cbfrl reads {VERSION}")

            def net(name, n):
                return [{"w": z[f"{name}/{i}/w"], "b": z[f"{name}/{i}/b"]} for i in range(n)]

            return Policy(
                kind=header["kind"],
                net=net("net", header["layers"]),
                shift=z["shift"],
                scale=z["scale"],
                clip=np.inf if header["clip"] is None else header["clip"],
                guide=net("guide", header["guide_layers"]) or None,
                low=z.get("low"),
                high=z.get("high"),
                info=header.get("info", {}),
            )
    except (KeyError, OSError, EOFError, json.JSONDecodeError, zipfile.BadZipFile) as e:
        raise ValueError(f"{file}: unreadable ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------------------------------------
# evaluation
