"""Checkpoints of a training run: written durably, verified on load, the previous good one kept.

A run directory holds up to two checkpoint folders, each with ``policy.pt``,
``value.pt``, ``value_optim.pt`` (torch ``state_dict`` files), ``state.json`` (the
loop's counters) and ``manifest.json`` (the sha256 and size of each of those files
and the iteration count; written last, so a folder with a manifest is complete):

* ``checkpoint/`` -- the newest;
* ``checkpoint.prev/`` -- the one before, the fallback when the newest is damaged.

A save writes ``checkpoint.tmp/`` (every file fsynced), then rotates: the old
``checkpoint.prev/`` is removed, ``checkpoint/`` becomes ``checkpoint.prev/`` (unless
it fails its manifest: a damaged checkpoint never displaces a good one), and
``checkpoint.tmp/`` becomes ``checkpoint/``; the folder is fsynced after each rename.
A kill at any point leaves at least one complete checkpoint.

Loading tries ``checkpoint/``, then ``checkpoint.prev/``: a folder counts when its
files match the manifest, load with ``torch.load(weights_only=True)`` (no code runs)
and fit the networks' shapes. A fallback prints one warning line naming the
iteration it continues from; when neither loads, :class:`UserError` says why.
Folders of older versions (``checkpoint.old/`` of the one-folder layout, no
manifest) still load, unverified, with a warning.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from manyhands.errors import UserError
from manyhands.files import fsync_path

if TYPE_CHECKING:
    from manyhands.learn.policies import GaussianMLPPolicy
    from manyhands.learn.value_fit import ValueFit

NEWEST, PREVIOUS, PARTIAL = "checkpoint", "checkpoint.prev", "checkpoint.tmp"
LEGACY = "checkpoint.old"  # left by an interrupted swap of the one-folder layout (before manifests)
MANIFEST = "manifest.json"
FILES = ("policy.pt", "value.pt", "value_optim.pt", "state.json")
FORMAT = 1


class CheckpointError(Exception):
    """A checkpoint folder that cannot be used; the message says why (internal: callers fall back)."""


def _sha256(data: bytes) -> str:
    """Hex digest of ``data``."""
    return hashlib.sha256(data).hexdigest()


def _write(path: Path, data: bytes) -> None:
    """Write and fsync one file."""
    with path.open("wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _torch_bytes(obj: Any) -> bytes:
    """``torch.save`` into memory (so that the manifest hashes exactly the bytes written)."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def has_checkpoint(run_dir: Path) -> bool:
    """Whether the run has any checkpoint folder (usable or not)."""
    return any((Path(run_dir) / name).is_dir() for name in (NEWEST, PREVIOUS, LEGACY))


def save_checkpoint(run_dir: Path, policy: GaussianMLPPolicy, value_fit: ValueFit, state: dict[str, Any]) -> Path:
    """Write a checkpoint of the networks, the value optimizer and ``state``; keep the previous good one."""
    run_dir = Path(run_dir)
    tmp, newest, previous = run_dir / PARTIAL, run_dir / NEWEST, run_dir / PREVIOUS
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    blobs = {"policy.pt": _torch_bytes(policy.state_dict()), "value.pt": _torch_bytes(value_fit.value.state_dict()),
             "value_optim.pt": _torch_bytes(value_fit.optimizer.state_dict()),
             "state.json": json.dumps(state, indent=1).encode()}
    for name, data in blobs.items():
        _write(tmp / name, data)
    manifest = {"format": FORMAT, "iteration": int(state["next_iteration"]),
                "files": {name: {"sha256": _sha256(data), "size": len(data)} for name, data in blobs.items()}}
    _write(tmp / MANIFEST, json.dumps(manifest, indent=1).encode())
    fsync_path(tmp)
    if newest.is_dir():
        if _damaged(newest):
            shutil.rmtree(newest)  # the good checkpoint.prev/ stays the fallback
        else:
            shutil.rmtree(previous, ignore_errors=True)
            fsync_path(run_dir)
            os.replace(newest, previous)
        fsync_path(run_dir)
    os.replace(tmp, newest)
    fsync_path(run_dir)
    if (run_dir / LEGACY).exists():
        shutil.rmtree(run_dir / LEGACY, ignore_errors=True)
    return newest


def _damaged(folder: Path) -> bool:
    """Whether a folder with a manifest fails it (a folder without one, an older version's, passes)."""
    if not (folder / MANIFEST).exists():
        return not all((folder / name).is_file() for name in FILES)
    try:
        read_checkpoint(folder, FILES, load=False)
    except CheckpointError:
        return True
    return False


def _read_manifest(folder: Path) -> dict[str, Any] | None:
    """The folder's manifest (None for an older version's folder without one)."""
    path = folder / MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_bytes())
        files = manifest["files"]
        if not isinstance(files, dict) or not isinstance(manifest["iteration"], int):
            raise TypeError("bad layout")
        for entry in files.values():
            if not isinstance(entry["sha256"], str) or not isinstance(entry["size"], int):
                raise TypeError("bad layout")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{MANIFEST} is unreadable ({exc})") from None
    return manifest


def read_checkpoint(folder: Path, names: tuple[str, ...] = FILES, load: bool = True) -> dict[str, Any]:
    """The files ``names`` of one checkpoint folder, checked against its manifest and loaded.

    ``.pt`` files become state dicts (``torch.load(weights_only=True)``), ``state.json``
    a dict; ``load=False`` only checks sizes and digests. Raises :class:`CheckpointError`.
    """
    manifest = _read_manifest(folder)
    contents: dict[str, Any] = {}
    for name in names:
        try:
            data = (folder / name).read_bytes()
        except OSError as exc:
            raise CheckpointError(f"{name}: {exc.strerror or exc}") from None
        if manifest is not None:
            entry = manifest["files"].get(name)
            if entry is None:
                raise CheckpointError(f"{name} is not in its {MANIFEST}")
            if len(data) != entry["size"]:
                raise CheckpointError(f"{name} has {len(data)} bytes, its {MANIFEST} says {entry['size']}")
            if _sha256(data) != entry["sha256"]:
                raise CheckpointError(f"{name} does not match the sha256 in its {MANIFEST}")
        if load:
            contents[name] = _load_bytes(name, data)
    if load and "state.json" in contents:
        next_it = contents["state.json"].get("next_iteration")
        if not isinstance(next_it, int) or next_it < 0:
            raise CheckpointError("state.json has no valid next_iteration")
        if manifest is not None and manifest["iteration"] != next_it:
            raise CheckpointError(f"state.json says iteration {next_it}, its {MANIFEST} {manifest['iteration']}")
    return contents


def _load_bytes(name: str, data: bytes) -> Any:
    """One checkpoint file's contents: a state dict for ``.pt``, a dict for ``.json``."""
    try:
        if name.endswith(".json"):
            value = json.loads(data)
        else:
            value = torch.load(io.BytesIO(data), weights_only=True)
    # torch raises RuntimeError, EOFError or pickle's errors for a damaged file: any of them means unusable.
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"{name} does not load ({' '.join(str(exc).split())[:200]})") from None
    if not isinstance(value, dict):
        raise CheckpointError(f"{name} holds a {type(value).__name__}, not a dict")
    return value


def check_fits(module: torch.nn.Module, state_dict: dict[str, Any], name: str) -> None:
    """Raise CheckpointError unless ``state_dict`` has exactly the module's entries and shapes."""
    expected = module.state_dict()
    if set(state_dict) != set(expected):
        missing, extra = sorted(set(expected) - set(state_dict)), sorted(set(state_dict) - set(expected))
        raise CheckpointError(f"{name} does not fit the network (missing {missing}, unexpected {extra})")
    for key, tensor in expected.items():
        value = state_dict[key]
        if not isinstance(value, torch.Tensor) or value.shape != tensor.shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise CheckpointError(f"{name}: {key} is {shape}, the network has {tuple(tensor.shape)}")


def _warn(message: str) -> None:
    """One warning line on stderr."""
    print(f"manyhands: warning: {message}", file=sys.stderr, flush=True)


def load_first_good(run_dir: Path, names: tuple[str, ...], use: Callable[[dict[str, Any]], None],
                    fallback_note: str) -> dict[str, Any]:
    """Contents of the newest checkpoint that verifies and that ``use`` accepts; warn on a fallback.

    ``use`` raises :class:`CheckpointError` to refuse a folder (its state dicts do not
    fit). ``fallback_note`` is formatted with ``iteration`` for the warning. Raises
    :class:`UserError` when there is no checkpoint or none is usable.
    """
    run_dir = Path(run_dir)
    problems: list[str] = []
    for name in (NEWEST, PREVIOUS, LEGACY):
        folder = run_dir / name
        if not folder.is_dir():
            if name == NEWEST and (run_dir / PREVIOUS).is_dir():
                problems.append(f"{NEWEST}/ is missing (a save was interrupted)")
            continue
        try:
            contents = read_checkpoint(folder, names)
            use(contents)
        except CheckpointError as exc:
            problems.append(f"{name}/ is damaged: {exc}")
            continue
        iteration = contents["state.json"]["next_iteration"]
        if not (folder / MANIFEST).exists():
            problems.append(f"{name}/ has no {MANIFEST} (an older version's), loaded unverified")
        if problems:
            _warn(f"{run_dir}: {'; '.join(problems)}; using {name}/, {fallback_note.format(iteration=iteration)}")
        return contents
    if not problems:
        raise UserError(f"{run_dir}: no checkpoint")
    raise UserError(f"{run_dir}: no usable checkpoint: {'; '.join(problems)}")


def load_checkpoint(run_dir: Path, policy: GaussianMLPPolicy, value_fit: ValueFit) -> dict[str, Any]:
    """Restore networks and value optimizer from the newest good checkpoint; returns its state.json."""

    def use(contents: dict[str, Any]) -> None:
        state = contents["state.json"]
        if not isinstance(state.get("env_steps"), int) or not isinstance(state.get("wall_time"), (int, float)):
            raise CheckpointError("state.json lacks env_steps or wall_time")
        check_fits(policy, contents["policy.pt"], "policy.pt")
        check_fits(value_fit.value, contents["value.pt"], "value.pt")
        try:  # validates the parameter groups before it changes anything
            value_fit.optimizer.load_state_dict(contents["value_optim.pt"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise CheckpointError(f"value_optim.pt does not fit the optimizer ({exc})") from None
        policy.load_state_dict(contents["policy.pt"])
        value_fit.value.load_state_dict(contents["value.pt"])

    return load_first_good(run_dir, FILES, use, "resuming after {iteration} iterations")["state.json"]
