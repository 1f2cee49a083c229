"""The Gymnasium ids of manyhands, registered by entry-point strings (nothing heavy is imported)."""

from __future__ import annotations

import difflib
import inspect
from dataclasses import dataclass, field
from typing import Any

from gymnasium.envs.registration import load_env_creator, register, registry

from manyhands.errors import UnknownNameError, UserError

RELOCATE_OBJECT_CHOICES = ("tomato_soup_can", "potted_meat_can", "mustard_bottle")
# Evaluation-only Relocate objects (manyhands.sim.objects.NOVEL_OBJECTS): never trained on.
NOVEL_OBJECT_CHOICES = ("novel_box", "novel_sphere", "novel_bottle", "novel_cylinder", "novel_hex_frustum")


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
            "object": ("tomato_soup_can", RELOCATE_OBJECT_CHOICES + NOVEL_OBJECT_CHOICES),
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
    # Dynamics randomization drawn per reset; a DomainRandomization config
    # (manyhands.sim.randomization, `--dr real`) sets these and adds object size,
    # joint damping / armature, action latency and control-rate jitter through a wrapper.
    "object_friction_scale": "1.0 or (low, high): object friction x this, drawn per reset",
    "object_density_scale": "1.0 or (low, high): object mass and inertia x this, drawn per reset",
    "finger_kp_scale": "1.0 or (low, high): finger PD stiffness x this, drawn per reset",
    "finger_kd_scale": "1.0 or (low, high): finger PD damping x this, drawn per reset",
    "object_pos_noise": "0.0: std (m) of Gaussian noise on the observed object position",
    "object_rot_noise": "0.0: std (rad) of the observed object orientation's random-rotation noise",
    "fixed_object_pose": "False: observe the (noisy) object pose of the reset all episode (the real robot's ICP once)",
    "teleop_filter_hz": 5.0,
    "hand_sensors": False,
}


def register_envs() -> None:
    """Register every manyhands id with Gymnasium (idempotent)."""
    for entry in ENVS:
        if entry.id not in registry:
            register(id=entry.id, entry_point=entry.entry_point, max_episode_steps=entry.max_episode_steps)


def resolve_env_id(name: object) -> str:
    """The registered Gymnasium id ``name`` means (``manyhands/`` may be left out); anything else is refused.

    This is the one check of an env id from a user or a file: ``gymnasium.make``
    reads ``module:Env`` as "import ``module``", so such ids never reach it.
    """
    if not isinstance(name, str) or not name:
        raise UserError(f"env id must be a non-empty string, got {name!r}")
    if ":" in name:
        raise UserError(f"env id {name!r} has the module:Env form, which would import the module; "
                        "only registered Gymnasium ids are accepted")
    register_envs()
    if name.startswith("Adroit"):  # gymnasium-robotics registers its ids only when asked
        import gymnasium
        import gymnasium_robotics

        gymnasium.register_envs(gymnasium_robotics)
    for candidate in (name, f"manyhands/{name}"):
        if candidate in registry:
            return candidate
    close = difflib.get_close_matches(name, list(registry), n=3)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    ids = ", ".join(e.id for e in ENVS)
    raise UnknownNameError(f"unknown env {name!r}: not a registered Gymnasium id; {hint}"
                           f"the manyhands envs are {ids} (`manyhands envs list`)")


def env_kwarg_names(env_id: str) -> set[str] | None:
    """Keyword arguments the env behind ``env_id`` takes (its class and the bases it passes ``**kwargs`` to).

    None where they cannot be told (a creator that takes ``**kwargs`` all the way up).
    """
    creator = load_env_creator(registry[env_id].entry_point)
    classes = creator.__mro__ if inspect.isclass(creator) else (creator,)
    names: set[str] = set()
    for cls in classes:
        init = cls.__init__ if inspect.isclass(cls) else cls
        if init is object.__init__:
            break
        params = inspect.signature(init).parameters.values()
        names |= {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self"}
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            return names
    return None


def check_env_kwargs(env_id: str, kwargs: dict[str, Any]) -> None:
    """Refuse keyword arguments the env does not take, naming the ones it does."""
    import gymnasium

    known = env_kwarg_names(env_id)
    if known is None:
        return
    # gymnasium.make's own arguments (max_episode_steps, ...) are not the env's.
    unknown = sorted(set(kwargs) - known - set(inspect.signature(gymnasium.make).parameters))
    if unknown:
        raise UserError(f"{env_id} takes no {', '.join(map(repr, unknown))}; it takes {', '.join(sorted(known))}")


def make_env(name: str, **kwargs: Any):
    """``gymnasium.make`` for a name a user gave: unknown ids and keyword arguments are one-line errors."""
    import gymnasium

    env_id = resolve_env_id(name)
    check_env_kwargs(env_id, kwargs)
    try:
        return gymnasium.make(env_id, **kwargs)
    except gymnasium.error.Error as exc:
        raise UserError(f"{env_id}: {exc}") from exc
