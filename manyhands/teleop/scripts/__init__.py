"""The scripted operator: synthetic human hand motion that solves each task, closed loop on the scene.

``make_script(task, shape)`` gives a :class:`TaskScript`; sample it at increasing
times to get :class:`HandTarget` frames (wrist pose in the world + the human
hand model's pose). :func:`run_direct` drives an env with a script directly
(no perception), for tests and benchmarks.
"""

from __future__ import annotations

from manyhands.errors import UserError
from manyhands.hand.shape import HandShape
from manyhands.teleop.scripts.base import HandTarget, TaskScript, run_direct

TASKS: tuple[str, ...] = ("relocate", "flip", "door")


def make_script(task: str, shape: HandShape, **kwargs) -> TaskScript:
    """The scripted operator of ``task`` ("relocate", "flip" or "door") for an operator of ``shape``."""
    if task == "relocate":
        from manyhands.teleop.scripts.relocate import RelocateScript

        return RelocateScript(shape, **kwargs)
    if task == "flip":
        from manyhands.teleop.scripts.flip import FlipScript

        return FlipScript(shape, **kwargs)
    if task == "door":
        from manyhands.teleop.scripts.door import DoorScript

        return DoorScript(shape, **kwargs)
    raise UserError(f"task must be one of {', '.join(TASKS)}, got {task!r}")


__all__ = ["TASKS", "HandTarget", "TaskScript", "make_script", "run_direct"]
