"""Literal fields are validated from their type hints (one list of values per option)."""

import typing
from dataclasses import fields, replace

import pytest

from cbfrl.algos import dqn, po, qlearning
from cbfrl.envs import intersection, locomotion
from cbfrl.experiments import table4

CONFIGS = [po.Config, dqn.Config, qlearning.Config, intersection.Scenario, locomotion.Spec, table4.Table4]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: f"{c.__module__}.{c.__name__}")
def test_every_literal_field_refuses_a_value_outside_its_hint_naming_the_values(cls):
    hints = typing.get_type_hints(cls)
    literal = [f.name for f in fields(cls) if typing.get_origin(hints[f.name]) is typing.Literal]
    assert literal, "each of these configs has an option typed Literal"
    base = cls() if cls is not locomotion.Spec else locomotion.SPECS["Hopper-v5"]
    for name in literal:
        values = typing.get_args(hints[name])
        with pytest.raises(ValueError, match=f"^{name} must be .*{values[-1]}, got 'nonsense'$"):
            replace(base, **{name: "nonsense"})
        for v in values:  # and every value of the hint is accepted (alone; some pairs are refused)
            try:
                replace(base, **{name: v})
            except ValueError as e:
                assert name not in str(e).split(" must be ")[0], e


def test_each_variant_has_its_parts_and_its_rule_in_one_table_each():
    """A variant is its entry in the config's VARIANTS (its parts) and in the learner's table of
    rules (PO's policy steps, DQN's TD targets): every value of ``variant``'s hint has both, and
    nothing else does."""
    from cbfrl.algos.dqn import learner
    from cbfrl.algos.po import steps

    for cls, tables in (
        (po.Config, (po.VARIANTS, steps.POLICY_STEPS)),
        (dqn.Config, (dqn.VARIANTS, learner.TD_TARGETS)),
    ):
        values = set(typing.get_args(typing.get_type_hints(cls)["variant"]))
        for table in tables:
            assert set(table) == values, (cls, sorted(table))
        for v in values:
            assert cls(variant=v).parts is tables[0][v]
