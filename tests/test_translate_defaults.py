"""The translation's per-hand and per-task retargeting defaults."""

from __future__ import annotations

from manyhands.retarget.translate import (
    TranslateConfig,
    default_retarget_configs,
    default_task_retarget_configs,
)

FLIP = "manyhands/FlipMug-v0"


def test_per_hand_and_per_task_defaults() -> None:
    hands = default_retarget_configs()
    for name in ("svh", "adroit"):
        assert hands[name].hand == name and hands[name].root.slack > 0
    assert "allegro" not in hands  # its own defaults: no slack
    assert hands["svh"].root.rotation_slack > 0  # its thumb goes where the operator's went with the wrist turned
    assert hands["adroit"].root.rotation_slack == 0
    flip = default_task_retarget_configs()[FLIP]
    assert flip["svh"].root.slack == 0  # two straight fingers in a mouth: the slack chased the curled ones
    assert flip["svh"].root.rotation_slack == 0  # and the turn did too (flip replay 6 -> 2 of 10 with it)
    assert flip["svh"].object_clearance.margin == hands["svh"].object_clearance.margin
    for name in ("allegro", "adroit"):  # fingertips onto the operator's touches, the palm free to let them
        assert flip[name].hand == name and flip[name].root.slack > 0 and flip[name].contact.weight > 0
    assert all(c.contact.weight == 0 for c in hands.values())  # off elsewhere
    config = TranslateConfig()
    assert config.retarget.keys() == hands.keys() and config.task_retarget.keys() == {FLIP}
