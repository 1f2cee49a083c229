"""A recording run's metadata file: which episodes (and other files) one run wrote into a folder.

Every ``teleop`` / ``operator`` run, and every scene of a ``serve`` run, that
records into a folder writes ``run_<id>.json`` there::

    {"run": "20260314T101502Z-3fa1", "command": "operator", "started": ..., "updated": ...,
     "episodes": [{"file": "episode_0004_seed0.h5", "seed": 0, "success": true, "steps": 250}, ...],
     "files": {"calibration": "calibration.json", "video": "operator_view_20260314T101502Z-3fa1.mp4"}}

and stores the id in each episode's metadata (``extra["run"]``), so a folder that
several runs recorded into tells its runs apart (``study summarize``). Per-run
files other than episodes (calibration, view video, summary) take their plain name
when it is free and ``NAME_<id>.EXT`` when an earlier run has it: no run's file
replaces another's.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import secrets
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from manyhands.errors import UserError
from manyhands.files import atomic_output

RUN_PREFIX = "run_"


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def new_run_id() -> str:
    """A fresh run id: UTC start time to the second and a random tag (``20260314T101502Z-3fa1``)."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + secrets.token_hex(2)


def free_path(path: str | Path, tag: str | None = None) -> Path:
    """``path`` if no file has that name, else ``STEM_<tag>.EXT`` (then ``STEM_<tag>_2.EXT``, ...)."""
    path = Path(path)
    if not path.exists():
        return path
    tag = tag or new_run_id()
    candidate, n = path.with_name(f"{path.stem}_{tag}{path.suffix}"), 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}_{tag}_{n}{path.suffix}")
    return candidate


def write_new(path: str | Path, write: Callable[[Path], Any], tag: str | None = None) -> Path:
    """Write a per-run file with ``write(tmp_path)`` under :func:`free_path`'s name, complete or not at all."""
    final = free_path(path, tag)
    with atomic_output(final, overwrite=False) as tmp:
        write(tmp)
    return final


@dataclass
class RunRecord:
    """The metadata file of one recording run into ``directory`` (written at the first :meth:`save`)."""

    directory: Path
    command: str = ""
    run_id: str = field(default_factory=new_run_id)
    started: str = field(default_factory=_now)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    _claimed: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        self.directory = Path(self.directory)

    @property
    def path(self) -> Path:
        """Where the record lives: ``DIRECTORY/run_<id>.json``."""
        return self.directory / f"{RUN_PREFIX}{self.run_id}.json"

    def claim(self) -> None:
        """Create the record's file exclusively (a clash with another run's draws a new id); idempotent."""
        if self._claimed:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            try:
                os.close(os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            except FileExistsError:
                self.run_id = new_run_id()
                continue
            self._claimed = True
            self.save()
            return
        raise UserError(f"{self.directory}: cannot create a run file")

    def per_run_path(self, name: str) -> Path:
        """A free path for a per-run file ``name`` (plain when free, else tagged with the run id)."""
        return free_path(self.directory / name, self.run_id)

    def write_file(self, role: str, name: str, write: Callable[[Path], Any]) -> Path:
        """Write a per-run file (``write(tmp_path)``), atomically and never over another's; listed under ``role``."""
        path = write_new(self.directory / name, write, self.run_id)
        self.add_file(role, path)
        return path

    def add_file(self, role: str, path: str | Path) -> None:
        """List a file this run wrote (``role``: calibration, video, summary, ...) and save."""
        self.files[role] = Path(path).name
        self.save()

    def add_episode(self, path: str | Path, seed: int | None, success: bool, steps: int) -> None:
        """List a finished episode of this run and save."""
        self.episodes.append({"file": Path(path).name, "seed": seed, "success": bool(success), "steps": int(steps)})
        self.save()

    def to_dict(self) -> dict[str, Any]:
        """The JSON content of the record."""
        return {"run": self.run_id, "command": self.command, "started": self.started, "updated": _now(),
                "episodes": list(self.episodes), "files": dict(self.files)}

    def save(self) -> None:
        """Write the record (complete or not at all; replacing only this run's own earlier version)."""
        self.claim()
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        with atomic_output(self.path) as tmp:
            tmp.write_text(text)


def read_runs(directory: str | Path) -> dict[str, dict[str, Any]]:
    """The run records in a folder: run id -> record (an unreadable record is left out)."""
    runs = {}
    for path in sorted(Path(directory).glob(f"{RUN_PREFIX}*.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(record, dict) and isinstance(record.get("run"), str):
            runs[record["run"]] = record
    return runs
