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
flushes, fsyncs and renames it to ``NAME.h5``; ``discard()`` deletes it. Neither
name is ever taken from an existing file: the partial file is created exclusively
and the final rename refuses an existing name (FileExistsError), so no recording
replaces another. The partial file holds the header (written and closed at once,
so it always opens); the steps go, every :data:`FLUSH_SECONDS`, to its step log
``NAME.partial.steps`` (:mod:`manyhands.data.steplog`), and into ``/steps`` at
``close``. A run that dies, even by ``kill -9``, leaves the pair, which
``read_episode(partial, allow_partial=True)`` reads, short of at most the last
second. :func:`read_episode` refuses partial, corrupt, truncated or wrong-schema
files with a ``UserError`` naming the file and the problem.

In a folder, episodes are numbered: :func:`new_episode_writer` takes the next
number no file (final or partial) in the folder has, so a second recording run
into the same folder continues the numbering.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import platform
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np

from manyhands.data.hdf5 import (
    DEFAULT_CHUNK,
    PARTIAL_SUFFIX,
    RowAppender,
    check_schema,
    finish_atomically,
    is_partial,
    open_for_reading,
    partial_path,
    read_json_attr,
    row_array,
    to_json,
)
from manyhands.data.steplog import StepLogWriter, log_path, read_step_log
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

# Buffered steps go to the step log this often: a hard kill loses less than a second.
FLUSH_SECONDS = 0.5
EPISODE_NUMBER = re.compile(r"^episode_(\d+)_")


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
    any extra numeric fields, the same in every step). Steps are buffered in memory
    and appended to the step log (``NAME.partial.steps``, :mod:`manyhands.data.steplog`)
    every :data:`FLUSH_SECONDS`; ``close()`` writes them into the HDF5 file. Leaving
    a ``with`` block without ``close()`` or ``discard()`` (an exception, a crash)
    keeps the partial file and its log for inspection; they never become a final file.
    An existing file at ``path`` or at its partial twin is a FileExistsError;
    ``overwrite=True`` replaces them (for tools that mean it; recorders never do).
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
        self.overwrite = overwrite
        self.chunk = max(1, int(chunk))
        self.partial = partial_path(self.path)
        self.log = log_path(self.partial)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if overwrite:
            self.log.unlink(missing_ok=True)
        try:
            # "x": a partial file here is an earlier recording's remains, the only copy of its steps.
            file = h5py.File(self.partial, "w" if overwrite else "x")
        except FileExistsError:
            raise FileExistsError(
                f"{self.partial} exists: an unfinished earlier recording (read_episode(..., allow_partial=True) "
                "reads it); choose another name"
            ) from None
        # The header is written and the file closed at once: whatever kills the process from
        # now on, the partial file opens (the steps go to the log until close()).
        with file:
            self._write_header(file, metadata)
        self._log: StepLogWriter | None = None
        self._specs: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        self._buffer: dict[str, list[np.ndarray]] = {}
        self._logged_at = 0.0  # monotonic time of the last write to the log
        self._n_steps = 0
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
        return self._n_steps

    def append(self, step: Mapping[str, np.ndarray | float | bool]) -> None:
        """Add one step (every required field; shapes as in STEP_FIELDS and as in earlier steps)."""
        if self._closed:
            raise UserError(f"{self.path}: the episode is already closed")
        if not self._specs:
            self._declare(step)
        arrays = {name: row_array(value) for name, value in step.items()}
        if arrays.keys() != self._specs.keys():
            missing = sorted(set(self._specs) - set(arrays))
            extra = sorted(set(arrays) - set(self._specs))
            raise UserError(
                f"step {self.n_steps}: fields differ from the first step (missing {missing}, unexpected {extra})"
            )
        copies = {}
        for name, a in arrays.items():
            shape, dtype = self._specs[name]
            if a.shape != shape:
                raise UserError(f"step {self.n_steps}: field {name!r} has shape {a.shape}, earlier steps {shape}")
            # Always a copy: callers reuse their buffers between steps (e.g. an mj_getState array).
            copies[name] = np.array(a, dtype=dtype, copy=True)
        for name, a in copies.items():  # all fields or none: a refused step leaves the buffer as it was
            self._buffer[name].append(a)
        self._n_steps += 1
        # One write of raw bytes twice a second (cheaper than HDF5 writes on the frame path,
        # docs/teleop/README.md#episode-files-runs-and-crashes): a hard kill loses at most the
        # steps since the last one.
        if time.monotonic() - self._logged_at >= FLUSH_SECONDS:
            self.flush()

    def _declare(self, step: Mapping[str, Any]) -> None:
        """Check the first step against the schema; it fixes every field's shape and dtype."""
        missing = [name for name in REQUIRED_STEP_FIELDS if name not in step]
        if missing:
            raise UserError(f"step {self.n_steps} lacks required field(s) {', '.join(missing)}")
        specs = {}
        for name, value in step.items():
            a = row_array(value)
            if name in STEP_FIELDS:
                shape, kind, _ = STEP_FIELDS[name]
                if shape is not None and a.shape != shape:
                    raise UserError(f"step {self.n_steps}: {name!r} has shape {a.shape}, expected {shape}")
                if shape is None and a.ndim != 1:
                    raise UserError(f"step {self.n_steps}: {name!r} must be a vector, got shape {a.shape}")
                if kind == "b" and a.dtype.kind not in "bi":
                    raise UserError(f"step {self.n_steps}: {name!r} must be a boolean, got {a.dtype}")
                # Required fields get fixed dtypes so every episode file reads alike.
                specs[name] = (a.shape, np.dtype(np.float64 if kind == "f" else bool))
            else:
                specs[name] = (a.shape, a.dtype)
        self._log = StepLogWriter(self.log, specs)
        self._specs = specs
        self._buffer = {name: [] for name in specs}
        self._logged_at = time.monotonic()

    def flush(self) -> None:
        """Append the buffered steps to the step log (the episode stays partial)."""
        self._logged_at = time.monotonic()
        if self._log is None or not self._buffer or not next(iter(self._buffer.values())):
            return
        self._log.append({name: np.stack(rows) for name, rows in self._buffer.items()})
        for rows in self._buffer.values():
            rows.clear()

    def close(self, success: bool, info: Mapping[str, Any] | None = None) -> Path:
        """Finish the episode: write the steps and mark complete, rename to the final path; returns that path."""
        if self._closed:
            raise UserError(f"{self.path}: the episode is already closed")
        if self.n_steps == 0:
            raise UserError(f"{self.path}: an episode needs at least one step (discard() an empty one)")
        final_info = to_json(dict(info or {}), "info")
        self.abandon()  # everything in the log, which is then the one source of the steps
        columns = read_step_log(self.log)
        if min(len(c) for c in columns.values()) != self.n_steps:
            raise RuntimeError(f"{self.log}: holds fewer steps than were appended")
        with h5py.File(self.partial, "r+") as file:
            rows = RowAppender(file.create_group("steps"), self.chunk)
            rows.declare({name: column[0] for name, column in columns.items()})
            rows.write_columns(columns)
            file.attrs.update({
                "complete": True, "success": bool(success), "n_steps": self.n_steps, "finished": _now(),
                "final_info": final_info,
            })
        final = finish_atomically(self.partial, self.path, overwrite=self.overwrite)
        self.log.unlink(missing_ok=True)
        return final

    def discard(self) -> None:
        """Abandon the episode: delete the partial file and its step log."""
        if self._log is not None:
            self._log.close()
        self._closed = True
        self.partial.unlink(missing_ok=True)
        self.log.unlink(missing_ok=True)

    def abandon(self) -> None:
        """Write the buffered steps to the log and close it, keeping what was recorded (the episode stays partial)."""
        if self._log is not None and not self._closed:
            self.flush()
            self._log.close()
        self._closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.abandon()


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
    """Load and check an episode file; a UserError names the file and what is wrong with a bad one.

    ``allow_partial`` reads an unfinished recording: the steps its step log holds
    (all but the last second of a killed run), or what an older writer flushed.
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
            if not complete and "steps" not in file:
                steps = _logged_steps(path)
            elif "steps" not in file:
                raise UserError(f"{path} lacks the /steps group")
            else:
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
    except UserError:
        raise
    except (OSError, KeyError, RuntimeError, TypeError, ValueError) as exc:
        # h5py reports damaged chunks, heaps and B-trees as OSError/KeyError/RuntimeError while reading.
        raise UserError(f"{path} is corrupt: {type(exc).__name__}: {exc}") from exc


def _logged_steps(partial: Path) -> dict[str, np.ndarray]:
    """The steps an unfinished recording's step log holds (none if it has no log yet)."""
    log = log_path(partial)
    if not log.exists():
        return {}  # stopped before its first step
    steps = read_step_log(log)
    absent = [name for name in REQUIRED_STEP_FIELDS if name not in steps]
    if steps and absent:
        raise UserError(f"{log} lacks required step field(s) {', '.join(absent)}")
    return steps


def episode_header(path: str | Path) -> dict[str, Any]:
    """An episode file's summary without its steps (complete, success, steps, task, seed, run); UserError if bad."""
    path = Path(path)
    file = open_for_reading(path, "manyhands episode")
    try:
        with file:
            check_schema(file, path, SCHEMA, SCHEMA_VERSION, "manyhands episode")
            complete = bool(file.attrs.get("complete", False))
            steps = file.get("steps")
            if complete:
                n_steps = int(file.attrs.get("n_steps", 0))
            elif steps is None:  # what a crash kept: the rows of the step log
                n_steps = min((len(c) for c in _logged_steps(path).values()), default=0)
            else:
                n_steps = min((len(d) for d in steps.values()), default=0)
            meta = file.get("meta")
            extra = read_json_attr(meta, "extra", path) if meta is not None and "extra" in meta.attrs else {}
            seed = int(meta.attrs.get("seed", -1)) if meta is not None else -1
            task = meta.attrs.get("task", "") if meta is not None else ""
            return {
                "path": str(path), "complete": complete, "success": bool(file.attrs.get("success", False)),
                "n_steps": n_steps, "task": task.decode() if isinstance(task, bytes) else str(task),
                "seed": None if seed < 0 else seed, "run": extra.get("run") if isinstance(extra, dict) else None,
            }
    except UserError:
        raise
    except (OSError, KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise UserError(f"{path} is corrupt: {type(exc).__name__}: {exc}") from exc


def list_episodes(directory: str | Path) -> list[Path]:
    """Finished episode files (``*.h5`` that are not ``.partial.h5``) in a directory, sorted."""
    return sorted(p for p in Path(directory).glob("*.h5") if not is_partial(p))


def list_partial_episodes(directory: str | Path) -> list[Path]:
    """Unfinished recordings (``*.partial.h5``: a run that stopped mid-episode) in a directory, sorted."""
    return sorted(Path(directory).glob("*" + PARTIAL_SUFFIX))


def unfinished_episodes(directory: str | Path) -> list[dict[str, Any]]:
    """The folder's unfinished recordings as ``{path, reason, steps}``: what readers skip, and say so."""
    entries = []
    for path in list_partial_episodes(directory):
        try:
            steps = episode_header(path)["n_steps"]
            reason = f"unfinished recording (.partial.h5, {steps} steps kept; read_episode(allow_partial=True))"
        except UserError as exc:
            steps, reason = 0, f"unfinished and unreadable: {exc}"
        entries.append({"path": str(path), "reason": reason, "steps": steps})
    return entries


def episode_file_name(number: int, seed: int | None) -> str:
    """The name of episode ``number`` of a folder: ``episode_0007_seed3.h5``."""
    return f"episode_{number:04d}_seed{'none' if seed is None else seed}.h5"


def next_episode_number(directory: str | Path) -> int:
    """One more than the highest episode number any file in the folder has (finished or partial); 0 if none."""
    numbers = [int(m.group(1)) for p in Path(directory).glob("episode_*.h5") if (m := EPISODE_NUMBER.match(p.name))]
    return max(numbers, default=-1) + 1


def new_episode_writer(
    directory: str | Path, seed: int | None, metadata: EpisodeMetadata | Mapping[str, Any]
) -> EpisodeWriter:
    """An EpisodeWriter for the folder's next free episode number: never an existing file's name.

    The one place recorders (``teleop``, ``operator``, the browser console) name
    episodes, so a second run into a folder continues the numbering. Claiming the
    partial file is exclusive: a run recording into the same folder at the same
    time takes the next number.
    """
    directory = Path(directory)
    number = next_episode_number(directory)
    for _ in range(10_000):
        try:
            return EpisodeWriter(directory / episode_file_name(number, seed), metadata)
        except FileExistsError:
            number += 1
    raise UserError(f"{directory}: no free episode number")
