"""The teleoperation episode file: one HDF5 file per episode, appended step by step.

Layout (schema ``manyhands/episode``, version :data:`SCHEMA_VERSION`)::

    /                attrs: schema, schema_version, complete, success, n_steps,
                            created, finished (ISO 8601 UTC), final_info (JSON)
    /meta            attrs: task, env_kwargs (JSON), seed (-1: none), timestep,
                            state_spec (mjtState bits given to mj_getState),
                            versions (JSON), extra (JSON)
    /meta/betas      (n_shape,) float64, the operator's shape (absent: unknown)
    /meta/hand_mjcf  string, the customized hand's MJCF text
    /steps/<field>   (T, ...) chunked, resizable, gzip; see STEP_FIELDS

Life cycle: :class:`EpisodeWriter` writes ``NAME.partial.h5``; ``close(success)``
flushes, fsyncs and renames it to ``NAME.h5``; ``discard()`` deletes it. A run
that dies leaves only the partial file. :func:`read_episode` refuses partial,
corrupt, truncated or wrong-schema files with a ``ValueError`` naming the problem.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np

from manyhands.data.hdf5 import (
    DEFAULT_CHUNK,
    RowAppender,
    check_schema,
    finish_atomically,
    is_partial,
    open_for_reading,
    partial_path,
    read_json_attr,
    to_json,
)
from manyhands.errors import UserError

SCHEMA = "manyhands/episode"
SCHEMA_VERSION = 1

# Per-step fields every episode has: name -> (trailing shape, None where it
# depends on the model; numpy dtype kind; meaning).
STEP_FIELDS: dict[str, tuple[tuple[int, ...] | None, str, str]] = {
    "time": ((), "f", "simulation time, s"),
    "landmarks_world": ((21, 3), "f", "MediaPipe world landmarks, m (NaN: no hand)"),
    "landmarks_image": ((21, 3), "f", "image landmarks: u, v px, relative z"),
    "pose": ((15, 3), "f", "fitted hand pose, rad (abd, flex, twist per joint)"),
    "wrist_pos": ((3,), "f", "wrist position, m"),
    "wrist_rot": ((3, 3), "f", "wrist rotation matrix"),
    "confidence": ((), "f", "shape-consistency confidence in [0, 1]"),
    "joint_targets": (None, "f", "PD targets sent to the actuators (nu,)"),
    "state": (None, "f", "full MuJoCo state from mj_getState(state_spec) (nstate,)"),
    "stage1": ((), "b", "task stage 1 reached (e.g. object grasped / handle turned)"),
    "stage2": ((), "b", "task stage 2 reached (e.g. object lifted / door opened)"),
    "success": ((), "b", "task success at this step"),
    "reward": ((), "f", "dense reward of this step"),
}
REQUIRED_STEP_FIELDS: tuple[str, ...] = tuple(STEP_FIELDS)


def default_state_spec() -> int:
    """``mjSTATE_INTEGRATION``: everything mj_step needs, so a stored state replays exactly."""
    import mujoco

    return int(mujoco.mjtState.mjSTATE_INTEGRATION)


def package_versions() -> dict[str, str]:
    """Versions of the packages that decide what an episode means (python, manyhands, mujoco, ...)."""
    versions = {"python": platform.python_version()}
    for name in ("manyhands", "mujoco", "numpy", "h5py", "mediapipe", "gymnasium"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


@dataclass
class EpisodeMetadata:
    """What an episode needs besides its steps to be understood and replayed."""

    task: str  # registered task / env id
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # gym.make(task, **env_kwargs) rebuilds the env
    seed: int | None = None  # reset seed of the episode
    betas: np.ndarray | None = None  # operator's shape parameters
    hand_mjcf: str = ""  # the customized hand's MJCF text
    timestep: float = 0.0  # control step, s
    state_spec: int = field(default_factory=default_state_spec)  # mjtState bits of the "state" field
    versions: dict[str, str] = field(default_factory=package_versions)
    extra: dict[str, Any] = field(default_factory=dict)  # free-form, JSON-serializable

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or not self.task:
            raise UserError("EpisodeMetadata.task must be a non-empty string")
        if self.betas is not None:
            self.betas = np.asarray(self.betas, dtype=float).reshape(-1)
        to_json(self.env_kwargs, "env_kwargs")  # fail at construction, not at the end of an episode
        to_json(self.extra, "extra")


@dataclass
class Episode:
    """One recorded episode: its metadata and every per-step array (T, ...)."""

    path: Path
    metadata: EpisodeMetadata
    steps: dict[str, np.ndarray]
    success: bool
    n_steps: int
    final_info: dict[str, Any]
    schema_version: int
    complete: bool = True

    def __len__(self) -> int:
        return self.n_steps

    def __getitem__(self, name: str) -> np.ndarray:
        return self.steps[name]


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


class EpisodeWriter:
    """Record one episode step by step into ``path`` (via ``path``'s ``.partial.h5`` twin).

    ``metadata`` is an :class:`EpisodeMetadata` or a dict of its fields.
    ``append(step)`` takes a dict holding every name of :data:`STEP_FIELDS` (plus
    any extra numeric fields, the same in every step). Leaving a ``with`` block
    without ``close()`` or ``discard()`` (an exception, a crash) keeps the
    partial file, flushed, for inspection; it never becomes a final file.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: EpisodeMetadata | Mapping[str, Any],
        overwrite: bool = False,
        chunk: int = DEFAULT_CHUNK,
    ) -> None:
        if not isinstance(metadata, EpisodeMetadata):
            metadata = EpisodeMetadata(**metadata)  # a dict of the same fields
        self.path = Path(path)
        if is_partial(self.path):
            raise UserError(f"{self.path}: give the final name, not the .partial.h5 one")
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists: choose another name or pass overwrite=True")
        self.metadata = metadata
        self.partial = partial_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A partial file here is a dead earlier attempt at this very episode.
        self._file: h5py.File | None = h5py.File(self.partial, "w")
        self._write_header(self._file, metadata)
        self._rows = RowAppender(self._file.create_group("steps"), chunk)
        self._closed = False

    @staticmethod
    def _write_header(file: h5py.File, meta: EpisodeMetadata) -> None:
        file.attrs.update({
            "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "complete": False, "success": False,
            "n_steps": 0, "created": _now(), "finished": "", "final_info": "{}",
        })
        group = file.create_group("meta")
        group.attrs.update({
            "task": meta.task,
            "env_kwargs": to_json(meta.env_kwargs, "env_kwargs"),
            "seed": -1 if meta.seed is None else int(meta.seed),
            "timestep": float(meta.timestep),
            "state_spec": int(meta.state_spec),
            "versions": to_json(meta.versions, "versions"),
            "extra": to_json(meta.extra, "extra"),
        })
        if meta.betas is not None:
            group.create_dataset("betas", data=np.asarray(meta.betas, dtype=np.float64))
        # A dataset, not an attribute: MJCF text can exceed HDF5's 64 KiB attribute limit.
        group.create_dataset("hand_mjcf", data=meta.hand_mjcf, dtype=h5py.string_dtype("utf-8"))

    @property
    def n_steps(self) -> int:
        """Steps appended so far."""
        return self._rows.n_rows

    def append(self, step: Mapping[str, np.ndarray | float | bool]) -> None:
        """Add one step (every required field; shapes as in STEP_FIELDS and as in earlier steps)."""
        if self._closed:
            raise UserError(f"{self.path}: the episode is already closed")
        if self._rows.specs:
            # The first step fixed every field's shape and dtype; the row appender holds
            # later steps to them (a live loop appends every control step).
            self._rows.append(step)
            return
        missing = [name for name in REQUIRED_STEP_FIELDS if name not in step]
        if missing:
            raise UserError(f"step {self.n_steps} lacks required field(s) {', '.join(missing)}")
        row = dict(step)
        for name, (shape, kind, _) in STEP_FIELDS.items():
            value = np.asarray(step[name])
            if shape is not None and value.shape != shape:
                raise UserError(f"step {self.n_steps}: {name!r} has shape {value.shape}, expected {shape}")
            if shape is None and value.ndim != 1:
                raise UserError(f"step {self.n_steps}: {name!r} must be a vector, got shape {value.shape}")
            if kind == "b" and value.dtype.kind not in "bi":
                raise UserError(f"step {self.n_steps}: {name!r} must be a boolean, got {value.dtype}")
            # Required fields get fixed dtypes so every episode file reads alike.
            row[name] = value.astype(np.float64 if kind == "f" else bool)
        self._rows.append(row)

    def flush(self) -> None:
        """Write buffered steps to the partial file (it stays partial)."""
        if self._file is not None:
            self._rows.flush()
            self._file.attrs["n_steps"] = self.n_steps
            self._file.flush()

    def close(self, success: bool, info: Mapping[str, Any] | None = None) -> Path:
        """Finish the episode: flush, mark complete, rename to the final path; returns that path."""
        if self._closed:
            raise UserError(f"{self.path}: the episode is already closed")
        if self.n_steps == 0:
            raise UserError(f"{self.path}: an episode needs at least one step (discard() an empty one)")
        assert self._file is not None
        self.flush()
        self._file.attrs.update({
            "complete": True, "success": bool(success), "finished": _now(),
            "final_info": to_json(dict(info or {}), "info"),
        })
        self._file.close()
        self._file = None
        self._closed = True
        return finish_atomically(self.partial, self.path)

    def discard(self) -> None:
        """Abandon the episode: close and delete the partial file."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._closed = True
        self.partial.unlink(missing_ok=True)

    def _abandon(self) -> None:
        """Close the partial file, keeping what was recorded (the episode stays unfinished)."""
        if self._file is not None:
            self.flush()
            self._file.close()
            self._file = None
        self._closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._abandon()


def _read_metadata(file: h5py.File, path: Path) -> EpisodeMetadata:
    if "meta" not in file:
        raise UserError(f"{path} lacks the /meta group")
    group = file["meta"]
    attrs = group.attrs
    for name in ("task", "seed", "timestep", "state_spec"):
        if name not in attrs:
            raise UserError(f"{path} lacks the metadata attribute {name!r}")
    if "hand_mjcf" not in group:
        raise UserError(f"{path} lacks /meta/hand_mjcf")
    task = attrs["task"]
    seed = int(attrs["seed"])
    raw_mjcf = group["hand_mjcf"][()]
    return EpisodeMetadata(
        task=task.decode() if isinstance(task, bytes) else str(task),
        env_kwargs=read_json_attr(group, "env_kwargs", path),
        seed=None if seed < 0 else seed,
        betas=np.asarray(group["betas"][()], dtype=float) if "betas" in group else None,
        hand_mjcf=raw_mjcf.decode() if isinstance(raw_mjcf, bytes) else str(raw_mjcf),
        timestep=float(attrs["timestep"]),
        state_spec=int(attrs["state_spec"]),
        versions=read_json_attr(group, "versions", path),
        extra=read_json_attr(group, "extra", path),
    )


def read_episode(path: str | Path, allow_partial: bool = False) -> Episode:
    """Load and check an episode file; a ValueError names what is wrong with a bad one.

    ``allow_partial`` reads an unfinished recording (what was flushed of it).
    """
    path = Path(path)
    file = open_for_reading(path, "manyhands episode")
    try:
        with file:
            version = check_schema(file, path, SCHEMA, SCHEMA_VERSION, "manyhands episode")
            complete = bool(file.attrs.get("complete", False))
            if not complete and not allow_partial:
                raise UserError(f"{path} is an unfinished episode (the recording stopped before close())")
            metadata = _read_metadata(file, path)
            if "steps" not in file:
                raise UserError(f"{path} lacks the /steps group")
            group = file["steps"]
            absent = [name for name in REQUIRED_STEP_FIELDS if name not in group]
            if absent and (complete or len(group)):
                raise UserError(f"{path} lacks required step field(s) {', '.join(absent)}")
            steps = {name: np.asarray(group[name][()]) for name in group}
            n_steps = int(file.attrs.get("n_steps", -1))
            if not complete:  # written up to a crash: the rows every field has
                n_steps = min((len(a) for a in steps.values()), default=0)
                steps = {name: a[:n_steps] for name, a in steps.items()}
            for name, values in steps.items():
                if len(values) != n_steps:
                    raise UserError(f"{path}: step field {name!r} has {len(values)} rows, the episode {n_steps}")
                shape = STEP_FIELDS.get(name, (None,))[0]
                if shape is not None and values.shape[1:] != shape:
                    raise UserError(f"{path}: step field {name!r} has shape {values.shape[1:]}, expected {shape}")
            return Episode(
                path=path, metadata=metadata, steps=steps, success=bool(file.attrs.get("success", False)),
                n_steps=n_steps, final_info=read_json_attr(file, "final_info", path), schema_version=version,
                complete=complete,
            )
    except (OSError, KeyError, RuntimeError, TypeError) as exc:
        # h5py reports damaged chunks, heaps and B-trees as OSError/KeyError/RuntimeError while reading.
        raise UserError(f"{path} is corrupt: {type(exc).__name__}: {exc}") from exc


def list_episodes(directory: str | Path) -> list[Path]:
    """Finished episode files (``*.h5`` that are not ``.partial.h5``) in a directory, sorted."""
    return sorted(p for p in Path(directory).glob("*.h5") if not is_partial(p))
