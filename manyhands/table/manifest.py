"""``grid.json``: the state of a grid folder, rewritten atomically after every stage.

::

    {"format": 1, "config": {...GridConfig...}, "updated": "2026-...",
     "stages": {"demos/door": {"status": "done", "seconds": 61.2, "finished": "...", ...},
                "train/door/adroit/dapg/seed0": {"status": "partial", "started": "..."},
                "train/door/svh/dapg/seed0": {"status": "failed", "reason": "training diverged: ..."}},
     "cells": {"door/adroit": {"status": "partial", "reasons": []}, ...}}

A stage is ``done``, ``partial`` (begun and not finished: running now, or killed)
or ``failed`` with a reason; a stage not listed has not begun. ``cells`` is derived
from the stages on every save: a cell is failed when one of its stages (its runs,
its task's demos and translation when it has a DAPG run) failed, done when all are
done, partial otherwise. One ``manyhands table`` at a time works in a folder (a
lock file that the OS releases when the process dies, even by SIGKILL).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

from manyhands.errors import UserError
from manyhands.files import atomic_output, output_dir
from manyhands.table.config import GridConfig, config_differences

FORMAT = 1
NAME = "grid.json"
LOCK = ".grid.lock"
DONE, PARTIAL, FAILED = "done", "partial", "failed"


def now() -> str:
    """UTC time to the second, ISO 8601."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def demos_key(task: str) -> str:
    """Stage name of a task's operator demos."""
    return f"demos/{task}"


def translate_key(task: str) -> str:
    """Stage name of a task's translation."""
    return f"translate/{task}"


def run_name(task: str, hand: str, algo: str, seed: int) -> str:
    """The part of a run's stage names after ``train/`` or ``eval/``."""
    return f"{task}/{hand}/{algo}/seed{seed}"


# ---- the folder's layout (relative to --out, so that a grid folder can move between machines)
def demos_dir(out: Path, task: str) -> Path:
    """The task's operator demos."""
    return Path(out) / "demos" / task


def translated_dir(out: Path, task: str) -> Path:
    """The task's translation: report.json and the Minari datasets under ``minari/``."""
    return Path(out) / "translated" / task


def run_dir(out: Path, task: str, hand: str, algo: str, seed: int) -> Path:
    """One training run (config.json, progress.csv, checkpoints, eval.json)."""
    return Path(out) / "runs" / task / hand / f"{algo}_seed{seed}"


class Manifest:
    """``OUT/grid.json`` of one grid, held under the folder's lock while a grid runs."""

    def __init__(self, out: Path, config: GridConfig, stages: dict[str, dict[str, Any]] | None = None) -> None:
        self.out, self.config = Path(out), config
        self.stages: dict[str, dict[str, Any]] = stages or {}
        self._lock_fd: int | None = None

    @property
    def path(self) -> Path:
        """Where the manifest lives."""
        return self.out / NAME

    # ---- opening ----------------------------------------------------------------
    @classmethod
    def open(cls, out: Path, config: GridConfig) -> Manifest:
        """The folder's manifest for ``config`` (a new one for a new folder); locks the folder.

        An existing grid of another budget is refused with one line naming the flags that
        differ. Otherwise the grid grows by ``config``'s cells (``manifest.config`` holds
        them all) and takes its settable fields.
        """
        out = Path(out)
        if out.is_dir() and not (out / NAME).exists() and any(p.name != LOCK for p in out.iterdir()):
            raise UserError(f"--out {out} is a non-empty folder without {NAME}: not a grid; choose another --out")
        output_dir(out)
        manifest = cls(out, config)
        manifest._lock()
        try:
            if manifest.path.exists():
                saved, manifest.stages = cls._read(manifest.path)
                differ = config_differences(saved, config)
                if differ:
                    raise UserError(f"{out} holds another grid: {'; '.join(differ)}; pass its flags or "
                                    "choose another --out")
                manifest.config = saved.grown_by(config)
            manifest.save()
        except BaseException:
            manifest.close()
            raise
        return manifest

    @staticmethod
    def _read(path: Path) -> tuple[GridConfig, dict[str, dict[str, Any]]]:
        """The config and stages of a grid.json, checked."""
        try:
            data = json.loads(path.read_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise UserError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise UserError(f"{path}: not a grid manifest of format {FORMAT}")
        stages = data.get("stages")
        if not isinstance(stages, dict) or not all(isinstance(v, dict) and v.get("status") in (DONE, PARTIAL, FAILED)
                                                   for v in stages.values()):
            raise UserError(f"{path}: stages must map names to records with a status")
        return GridConfig.from_dict(data.get("config"), str(path)), stages

    def _lock(self) -> None:
        """Take the folder's lock, or refuse: another grid process is working in it."""
        try:
            import fcntl
        except ImportError:  # no flock (Windows): one process per folder is then up to the user
            return
        fd = os.open(self.out / LOCK, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise UserError(f"{self.out}: another `manyhands table` is working in this folder") from None
        self._lock_fd = fd

    def close(self) -> None:
        """Release the folder's lock."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # ---- stages -----------------------------------------------------------------
    def status(self, key: str) -> str | None:
        """A stage's status (None: not begun)."""
        return self.stages.get(key, {}).get("status")

    def record(self, key: str) -> dict[str, Any]:
        """A stage's record (empty when not begun)."""
        return self.stages.get(key, {})

    def begin(self, key: str, **values: Any) -> None:
        """Mark a stage begun (partial) and save."""
        self.stages[key] = {"status": PARTIAL, "started": now(), **values}
        self.save()

    def finish(self, key: str, seconds: float, **values: Any) -> None:
        """Mark a stage done and save."""
        self.stages[key] = {**self.stages.get(key, {}), "status": DONE, "seconds": round(seconds, 1),
                            "finished": now(), **values}
        self.stages[key].pop("reason", None)
        self.save()

    def fail(self, key: str, reason: str, seconds: float = 0.0, **values: Any) -> None:
        """Mark a stage failed with a one-line reason and save."""
        self.stages[key] = {**self.stages.get(key, {}), "status": FAILED, "reason": reason,
                            "seconds": round(seconds, 1), "finished": now(), **values}
        self.save()

    def forget(self, key: str) -> None:
        """Drop a stage's record (it will run again); saved with the next change."""
        self.stages.pop(key, None)

    # ---- cells ------------------------------------------------------------------
    def cell_stages(self, task: str, hand: str) -> list[str]:
        """The stages a cell's result depends on."""
        keys = []
        if "dapg" in self.config.algos:
            keys += [demos_key(task), translate_key(task)]
        for algo in self.config.algos:
            for seed in self.config.seeds:
                name = run_name(task, hand, algo, seed)
                keys += [f"train/{name}", f"eval/{name}"]
        return keys

    def cell_status(self, task: str, hand: str) -> dict[str, Any]:
        """``{"status": done | partial | failed, "reasons": [...]}`` of a cell."""
        statuses = [self.status(k) for k in self.cell_stages(task, hand)]
        reasons = [f"{k}: {self.stages[k]['reason']}" for k in self.cell_stages(task, hand)
                   if self.status(k) == FAILED]
        status = FAILED if reasons else DONE if all(s == DONE for s in statuses) else PARTIAL
        return {"status": status, "reasons": reasons}

    def save(self) -> None:
        """Write grid.json atomically (a kill leaves the previous complete one)."""
        data = {"format": FORMAT, "config": self.config.to_dict(), "updated": now(), "stages": self.stages,
                "cells": {f"{t}/{h}": self.cell_status(t, h) for t, h in self.config.cells}}
        with atomic_output(self.path) as tmp:
            tmp.write_text(json.dumps(data, indent=1))
