"""The docs' worked examples run: every ``python`` block of a guide, in order, in one namespace
(their asserts are the guide's claims)."""

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
GUIDES = ["barriers.md"]


def blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.mark.parametrize("guide", GUIDES)
def test_a_guides_examples_run_and_hold(guide):
    code = blocks((DOCS / guide).read_text())
    assert len(code) >= 5
    namespace: dict = {"__name__": f"docs.{guide}"}
    for i, block in enumerate(code):
        exec(compile(block, f"{guide} block {i + 1}", "exec"), namespace)
