"""Translated demonstrations as Minari datasets: one per (task, object, hand), local only.

Datasets live under ``MINARI_DATASETS_PATH`` (given as ``root``, or the
variable as the user set it, or Minari's default); nothing is uploaded. Each
dataset carries the env spec that recreates its env
(``minari.load_dataset(id).recover_environment()`` builds
``manyhands/<Task>-v0`` with the dataset's hand and object), and each episode:

* the Minari fields: observations (T + 1), actions (T, normalized, as the env
  takes them), rewards, terminations, truncations;
* ``infos`` (T + 1 rows, row 0 from reset): ``success``, ``stage1``, ``stage2``,
  ``unstable``, and, state-aligned, ``actuator_force`` (inverse-dynamics force
  per robot actuator, root first), ``joint_torque`` (``qfrc_inverse`` per robot
  joint) and ``reference_qpos`` (the filtered retargeted joint trajectory);
* episode metadata (HDF5 attributes, ``dataset.storage.get_episode_metadata``):
  source episode file and seed, mean / max keypoint error (mm), replay success,
  tracking errors, action saturation.

Only the ``minari[hdf5]`` extra is needed: ``create_dataset_from_buffers`` does
not use the JAX that ``minari[create]`` pulls in.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError

NAMESPACE = "manyhands"
# Short dataset names of the registered tasks (gymnasium id -> name stem).
TASK_NAMES = {
    "manyhands/Relocate-v0": "relocate",
    "manyhands/FlipMug-v0": "flip_mug",
    "manyhands/OpenDoor-v0": "open_door",
}


def dataset_id(task: str, env_kwargs: dict[str, Any], hand: str, version: int = 0) -> str:
    """The dataset id of a (task, object, hand) cell, e.g. ``manyhands/relocate-tomato_soup_can-allegro-v0``."""
    stem = TASK_NAMES.get(task) or task.split("/")[-1].rsplit("-v", 1)[0].lower()
    parts = [stem] + ([str(env_kwargs["object"])] if env_kwargs.get("object") else []) + [hand]
    return f"{NAMESPACE}/{'-'.join(parts)}-v{version}"


def env_spec_for(task: str, env_kwargs: dict[str, Any], hand: str):
    """The registered EnvSpec of ``task`` with the hand and task kwargs filled in (what recreates the env)."""
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the env ids)

    spec = gym.spec(task)
    return dataclasses.replace(spec, kwargs={**spec.kwargs, **env_kwargs, "hand": hand})


@contextlib.contextmanager
def datasets_root(root: str | Path | None) -> Iterator[Path | None]:
    """Point ``MINARI_DATASETS_PATH`` at ``root`` for the block (None: leave it as it is)."""
    if root is None:
        yield Path(os.environ["MINARI_DATASETS_PATH"]) if "MINARI_DATASETS_PATH" in os.environ else None
        return
    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield root
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _buffer(demo, index: int):
    """A Minari EpisodeBuffer of one translated demo."""
    from minari.data_collector import EpisodeBuffer

    replay, translated = demo.replay, demo.translated
    n = len(replay.observations)
    infos: dict[str, np.ndarray] = {k: np.asarray(v) for k, v in replay.infos.items()}
    infos["actuator_force"] = translated.actuator_force[:n].astype(np.float32)
    infos["joint_torque"] = translated.joint_torque[:n].astype(np.float32)
    infos["reference_qpos"] = translated.qpos[:n].astype(np.float32)
    return EpisodeBuffer(
        id=index, seed=demo.seed, observations=replay.observations, actions=translated.actions[: n - 1],
        rewards=replay.rewards, terminations=replay.terminations, truncations=replay.truncations, infos=infos,
    )


def write_dataset(demos: Sequence[Any], dataset: str, env_spec, root: str | Path | None = None,
                  overwrite: bool = True, description: str | None = None):
    """Write ``demos`` (TranslatedDemo, one hand and task) as Minari dataset ``dataset``; returns the MinariDataset."""
    import minari

    if not demos:
        raise UserError(f"{dataset}: no demos to write")
    with datasets_root(root):
        if dataset in minari.list_local_datasets():
            if not overwrite:
                raise FileExistsError(f"Minari dataset {dataset} exists (pass overwrite=True to replace it)")
            minari.delete_dataset(dataset)
        hand = demos[0].hand
        with warnings.catch_warnings():
            # A local dataset has no permalink or contact address to give.
            warnings.filterwarnings("ignore", message=r"`(code_permalink|author_email)` is set to None")
            data = minari.create_dataset_from_buffers(
                dataset_id=dataset,
                buffer=[_buffer(d, i) for i, d in enumerate(demos)],
                env=env_spec,
                eval_env=env_spec,
                algorithm_name="manyhands translate: keypoint retargeting, low-pass, inverse dynamics, replay check",
                author="manyhands",
                description=description or (
                    f"Customized-hand teleoperation demos translated to the {hand} hand and replay-checked "
                    "open loop; infos hold inverse-dynamics torques, episode metadata the translation errors."
                ),
            )
        data.storage.update_episode_metadata([d.metadata() for d in demos], range(len(demos)))
        return data


def write_datasets(demos: Sequence[Any], root: str | Path | None = None, overwrite: bool = True) -> dict[str, str]:
    """One dataset per (task, object, hand) of ``demos``; returns {"task|object|hand": dataset id}."""
    cells: dict[tuple[str, str, str], list[Any]] = {}
    for demo in demos:
        key = (demo.task, str(demo.env_kwargs.get("object") or "-"), demo.hand)
        cells.setdefault(key, []).append(demo)
    written = {}
    for (task, _, hand), group in sorted(cells.items()):
        name = dataset_id(task, group[0].env_kwargs, hand)
        write_dataset(group, name, env_spec_for(task, group[0].env_kwargs, hand), root, overwrite)
        written["|".join((task, str(group[0].env_kwargs.get("object") or "-"), hand))] = name
    return written


def load_dataset(dataset: str, root: str | Path | None = None):
    """``minari.load_dataset`` from ``root`` (default: ``MINARI_DATASETS_PATH`` as set)."""
    import minari

    with datasets_root(root):
        return minari.load_dataset(dataset)


def episode_metadata(data, index: int) -> dict[str, Any]:
    """The translation metadata of episode ``index`` of a loaded dataset (plain Python values)."""
    meta = dict(next(iter(data.storage.get_episode_metadata([index]))))
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in meta.items()}
