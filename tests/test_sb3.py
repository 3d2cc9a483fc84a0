"""The Stable-Baselines3 example: PPO with and without the SafetyFilter (the `sb3` extra).

Skipped where stable-baselines3 is not installed, except when CBFRL_REQUIRE_SB3=1 (as in CI).
"""

import importlib.util
import os
from pathlib import Path

import pytest

if os.environ.get("CBFRL_REQUIRE_SB3") != "1":
    pytest.importorskip("stable_baselines3")


def load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "sb3_safety_filter.py"
    spec = importlib.util.spec_from_file_location("sb3_safety_filter", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sb3_ppo_violates_without_the_filter_and_only_on_infeasible_steps_with_it(tmp_path):
    example = load_example()
    steps = 3_000
    raw = example.train(False, steps, seed=0)
    safe = example.train(True, steps, seed=0)
    assert raw.steps >= steps and safe.steps >= steps
    assert len(raw.violation_steps) >= 0.9 * raw.episodes  # nearly every episode ends on a violation
    assert len(raw.violation_steps) > 50
    # exact model, invariant rows: never infeasible, never a violation
    assert safe.infeasible == 0 and safe.violation_steps == []
    example.figure({"PPO": raw, "PPO + SafetyFilter": safe}, steps, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
