"""Task names of the command line -> registered env ids."""

from __future__ import annotations

import math

from manyhands.errors import UserError

ENV_IDS = {"relocate": "manyhands/Relocate-v0", "flip": "manyhands/FlipMug-v0", "door": "manyhands/OpenDoor-v0"}
RELOCATE_OBJECTS = ("tomato_soup_can", "potted_meat_can", "mustard_bottle")
# Box-shaped objects come at a random yaw, so the operator must turn the wrist
# (a cylinder looks the same at every yaw).
BOX_OBJECTS = ("potted_meat_can", "mustard_bottle")


def env_id_and_kwargs(task: str, object_name: str | None = None) -> tuple[str, dict]:
    """The env id and kwargs (``object`` for relocate) of a CLI task."""
    if task not in ENV_IDS:
        raise UserError(f"unknown task {task!r}: use one of {', '.join(ENV_IDS)}")
    kwargs: dict = {}
    if task == "relocate":
        kwargs["object"] = object_name or RELOCATE_OBJECTS[0]
        if kwargs["object"] in BOX_OBJECTS or _added_box(kwargs["object"]):
            kwargs["object_yaw_range"] = math.pi
    elif object_name is not None:
        raise UserError(f"--object applies to the relocate task only, not {task!r}")
    return ENV_IDS[task], kwargs


def _added_box(name: str) -> bool:
    """Whether ``name`` is a box-like object added from a mesh (it comes at a random yaw, as the YCB boxes do)."""
    from manyhands.sim.objects import NOVEL_OBJECTS, OBJECTS

    if name in OBJECTS:
        return False
    from manyhands.sim.object_library import load_object
    from manyhands.teleop.scripts.relocate import default_grasp

    return default_grasp(load_object(name, builtin=RELOCATE_OBJECTS + NOVEL_OBJECTS).size).box
