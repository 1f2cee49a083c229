"""The Gymnasium ids of manyhands, registered by entry-point strings (nothing heavy is imported)."""

from __future__ import annotations

from dataclasses import dataclass, field

from gymnasium.envs.registration import register, registry

RELOCATE_OBJECT_CHOICES = ("tomato_soup_can", "potted_meat_can", "mustard_bottle")


@dataclass(frozen=True)
class EnvEntry:
    """One registered environment: where its class lives and what it takes."""

    id: str
    entry_point: str
    max_episode_steps: int
    description: str
    # Task-specific keyword arguments: name -> (default, allowed values or a hint).
    kwargs: dict[str, tuple[object, object]] = field(default_factory=dict)


_HAND = ("customized", "any name from `manyhands hands list`")

ENVS: tuple[EnvEntry, ...] = (
    EnvEntry(
        "manyhands/Relocate-v0", "manyhands.sim.tasks.relocate:RelocateEnv", 250,
        "carry a YCB object to a target 0.25 m above the table",
        {
            "object": ("tomato_soup_can", RELOCATE_OBJECT_CHOICES),
            "hand": _HAND,
            "ycb_root": (None, "a directory in the official YCB layout: real meshes instead of primitives"),
            "object_yaw_range": (0.0, "half-width of the random start yaw (rad)"),
        },
    ),
    EnvEntry(
        "manyhands/FlipMug-v0", "manyhands.sim.tasks.flip_mug:FlipMugEnv", 200,
        "stand a mug lying on its side upright",
        {"hand": _HAND, "ycb_root": (None, "a directory in the official YCB layout: the real 025_mug mesh")},
    ),
    EnvEntry(
        "manyhands/OpenDoor-v0", "manyhands.sim.tasks.open_door:OpenDoorEnv", 250,
        "turn the handle to unlock a door, then pull it past 60 degrees", {"hand": _HAND},
    ),
)

# Keyword arguments every env takes (ManyHandsEnv); shown by `manyhands envs list --all`.
COMMON_KWARGS: dict[str, object] = {
    "hand_kwargs": None,
    "reward_type": "dense | sparse",
    "render_mode": "None | rgb_array",
    "render_width": 480,
    "render_height": 480,
    "render_camera": "operator | side | top",
    "object_friction_scale": "1.0 or (low, high)",
    "object_density_scale": "1.0 or (low, high)",
    "finger_kp_scale": "1.0 or (low, high)",
    "finger_kd_scale": "1.0 or (low, high)",
    "object_pos_noise": 0.0,
    "object_rot_noise": 0.0,
    "fixed_object_pose": False,
    "teleop_filter_hz": 5.0,
    "hand_sensors": False,
}


def register_envs() -> None:
    """Register every manyhands id with Gymnasium (idempotent)."""
    for entry in ENVS:
        if entry.id not in registry:
            register(id=entry.id, entry_point=entry.entry_point, max_episode_steps=entry.max_episode_steps)
