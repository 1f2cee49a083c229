"""Shadow Dexterous Hand (right) from the gymnasium-robotics assets, built through the add-a-hand path.

Source: ``gymnasium_robotics/envs/assets/hand/reach.xml`` (OpenAI's Shadow hand
model; meshes shipped with gymnasium-robotics). The whole description lives in
``manyhands/robots/hands/shadow.yaml``, the worked example of
:mod:`manyhands.robots.from_yaml`: wrist subtree only, wrist joints rigid,
model names kept verbatim (``robot0:FFJ3`` ...), the J0 joints coupled to J1 by
the model's own tendons, and its 18 finger position actuators kept.
"""

from __future__ import annotations

from typing import Any

from manyhands.robots.base import RobotHand
from manyhands.robots.from_yaml import HANDS_DIR, build_from_config, load_hand_config

SHADOW_YAML = HANDS_DIR / "shadow.yaml"


def build_shadow(**overrides: Any) -> RobotHand:
    """Flying Shadow hand from ``hands/shadow.yaml`` (keyword overrides replace config fields)."""
    return build_from_config(load_hand_config(SHADOW_YAML), **overrides)
