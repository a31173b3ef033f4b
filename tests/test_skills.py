"""Skill planning: concurrency -> precedence -> DAG layers, and the rejected cases."""

import doctest

import pytest

import hmg_warp.skills
from hmg_warp.skills import SkillGraphError, skill_layers
from hmg_warp.tasks.benchmark import TASKS


def test_doctest():
    assert doctest.testmod(hmg_warp.skills).failed == 0


def test_table_to_shelf_has_two_layers():
    """The paper's Table-to-Shelf example: both picks, then both places."""
    t = TASKS["box_table_to_shelf"]
    layers = skill_layers({s.name: s.eef for s in t.skills}, t.precedence, t.concurrency)
    assert layers == [["pick_left", "pick_right"], ["place_left", "place_right"]]


def test_every_benchmark_task_schedules():
    for t in TASKS.values():
        layers = skill_layers({s.name: s.eef for s in t.skills}, t.precedence, t.concurrency)
        assert sorted(n for layer in layers for n in layer) == sorted(s.name for s in t.skills)


def test_chain_and_independent_skills():
    sk = {"a": "left_hand", "b": "right_hand", "c": "left_hand", "d": "right_hand"}
    assert skill_layers(sk, precedence=[("a", "c"), ("c", "d")]) == [["a", "b"], ["c"], ["d"]]
    # Transitive constraints through a concurrent set.
    assert skill_layers(sk, precedence=[("a", "b")], concurrency=[("b", "c")]) == [["a", "d"], ["b", "c"]]


@pytest.mark.parametrize("prec, conc, match", [
    ([("a", "b"), ("b", "a")], [], "cycle"),
    ([("a", "b"), ("b", "c"), ("c", "a")], [], "cycle"),
    ([("a", "b")], [("a", "b")], "contradicts concurrency"),
    ([], [("a", "c")], "two skills in one layer"),
    ([("a", "zz")], [], "unknown skill 'zz'"),
])
def test_rejected(prec, conc, match):
    sk = {"a": "left_hand", "b": "right_hand", "c": "left_hand"}
    with pytest.raises(SkillGraphError, match=match):
        skill_layers(sk, prec, conc)


def test_same_eef_without_order_is_rejected():
    with pytest.raises(SkillGraphError, match="left_hand"):
        skill_layers({"a": "left_hand", "b": "left_hand"})
