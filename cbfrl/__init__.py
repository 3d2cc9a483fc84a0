"""cbfrl: safe reinforcement learning by statewise projection with control barrier functions."""

from cbfrl import evaluate as evaluate  # (cbfrl eval: cbfrl.evaluate.evaluate(run_dir))
from cbfrl.barriers import ControlAffine, DiscreteAffine, Linear, Power, cbf_rows, lie_derivatives
from cbfrl.policies import Policy, load_policy
from cbfrl.projection import (
    DiscreteProjection,
    Projection,
    project,
    project_box,
    project_halfspace,
    safe_argmax,
    safe_mask,
)

__version__ = "0.1.0"


def __getattr__(name: str):
    # cbfrl.train is cbfrl.runs.train, imported on first use: the run machinery brings every
    # algorithm and environment (MuJoCo included), which `import cbfrl` should not pay for
    if name == "train":
        from cbfrl.runs import train

        return train
    raise AttributeError(f"module 'cbfrl' has no attribute {name!r}")


__all__ = [
    "ControlAffine",
    "DiscreteAffine",
    "DiscreteProjection",
    "Linear",
    "Policy",
    "Power",
    "Projection",
    "cbf_rows",
    "lie_derivatives",
    "load_policy",
    "project",
    "project_box",
    "project_halfspace",
    "safe_argmax",
    "safe_mask",
    "train",
]
