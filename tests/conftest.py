"""Fixtures and helpers shared by the test modules.

Test modules never import each other: what more than one module needs lives here.
Fixtures are found by name; the plain helpers (``customized_source``, the task/hand
tables of the simulation tests) are imported with ``from conftest import ...``, as
parametrize lists must exist when a module is collected. Everything heavy is imported
inside the helpers, so a module that does not use them does not pay for them.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import pytest

from manyhands.perception.hand_model_file import WHEEL_BUNDLE_SHA256, fetch_hand_model


@pytest.fixture(scope="session")
def hand_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """hand_landmarker.task built from the mediapipe 0.10.21 wheel, once per test run.

    ``$MANYHANDS_MEDIAPIPE_WHEEL`` may name a local copy of the wheel; otherwise it is
    downloaded from PyPI (``pip download``), as a user without Google's file would.
    """
    wheel = os.environ.get("MANYHANDS_MEDIAPIPE_WHEEL")
    cache = tmp_path_factory.mktemp("mediapipe_model")
    path, digest = fetch_hand_model(cache, source="wheel", wheel=Path(wheel) if wheel else None)
    assert digest == WHEEL_BUNDLE_SHA256
    return path


# ------------------------------------------------------------------ retargeting sources


@functools.cache
def customized_source(n_frames: int = 60, seed: int = 0, frames_per_key: int = 6):
    """The customized hand's keypoints along a random motion (root moving and turning too).

    A :class:`manyhands.retarget.SourceKeypoints`, cached per arguments (do not modify it).
    """
    import numpy as np

    from manyhands.hand import random_pose_sequence
    from manyhands.retarget import source_from_customized
    from manyhands.robots.customized import pose_to_qpos

    rng = np.random.default_rng(seed)
    pose = random_pose_sequence(rng, n_frames, n_keys=max(2, n_frames // frames_per_key), scale=1.0)
    qpos = np.zeros((n_frames, 51))
    qpos[:, 6:] = pose_to_qpos(pose)
    qpos[:, :3] = np.linspace([0.0, 0.0, 0.2], [0.05, -0.05, 0.25], n_frames)
    qpos[:, 3:6] = np.linspace([0.2, -0.3, 0.5], [-0.3, 0.4, -0.8], n_frames)
    return source_from_customized(_built_hand("customized"), qpos)


@functools.cache
def _built_hand(name: str):
    from manyhands.robots.registry import build_hand

    return build_hand(name)


# ------------------------------------------------------------------ every task x every hand

SIM_TASKS = {
    "relocate": ("manyhands/Relocate-v0", {"object": "tomato_soup_can"}),
    "relocate_potted": ("manyhands/Relocate-v0", {"object": "potted_meat_can"}),
    "relocate_mustard": ("manyhands/Relocate-v0", {"object": "mustard_bottle"}),
    "flip_mug": ("manyhands/FlipMug-v0", {}),
    "open_door": ("manyhands/OpenDoor-v0", {}),
}


@functools.cache
def _sim_hand_params() -> tuple:
    """Every registered hand; one whose module has not landed yet is skipped, not failed."""
    from manyhands.robots.registry import build_hand, list_hands

    params = []
    for name in list_hands():
        try:
            build_hand(name)
        except ModuleNotFoundError as exc:
            if not (exc.name or "").startswith("manyhands"):
                raise
            params.append(pytest.param(name, marks=pytest.mark.skip(reason=f"hand module missing: {exc.name}")))
            continue
        params.append(name)
    return tuple(params)


_SIM_ENVS: dict = {}


def make_sim_env(task: str, hand: str):
    """A cached raw env of ``SIM_TASKS[task]`` with ``hand`` (building each pair once keeps the suite fast)."""
    key = (task, hand)
    if key not in _SIM_ENVS:
        import gymnasium as gym

        import manyhands  # noqa: F401  (registers the ids)

        env_id, kwargs = SIM_TASKS[task]
        _SIM_ENVS[key] = gym.make(env_id, hand=hand, **kwargs).unwrapped
    return _SIM_ENVS[key]


def __getattr__(name: str):
    """``SIM_HANDS``: the parametrize list of every registered hand, built on first use."""
    if name == "SIM_HANDS":
        return list(_sim_hand_params())
    raise AttributeError(name)


def scripted_relocate_session(out_dir, seed: int = 0):
    """A calibrated teleop session of the scripted operator (hand shape ``seed``) on Relocate, tomato soup can."""
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the ids)
    from manyhands.hand.shape import HandShape
    from manyhands.teleop.operator import ScriptedOperator
    from manyhands.teleop.session import TeleopSession

    env_id, kwargs = "manyhands/Relocate-v0", {"object": "tomato_soup_can"}
    shape = HandShape.random(seed)
    env = gym.make(env_id, hand="customized", hand_kwargs={"shape": shape}, **kwargs)
    session = TeleopSession(env, ScriptedOperator("relocate", shape, seed=seed), out_dir=out_dir, env_id=env_id,
                            env_kwargs=dict(kwargs))
    session.calibrate()
    return session


def wait_until(predicate, timeout: float = 20.0, every: float = 0.05) -> bool:
    """Poll ``predicate`` until it holds (True) or ``timeout`` seconds pass (False)."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(every)
    return False
