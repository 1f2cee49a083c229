"""The four stages of a grid cell, each the ``manyhands`` command a user would run, called in-process.

Each function either returns what the manifest records about the stage or raises
:class:`StageFailed` with the one-line reason the table shows. A stage that writes
a folder (demos, translation) writes ``NAME.partial/`` and renames it when complete,
so a finished folder is always whole and a killed stage starts again from nothing.
Training writes its run folder itself and resumes from its checkpoint
(``train --resume``); evaluation writes ``eval.json`` atomically.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

from manyhands.files import atomic_output, fsync_path
from manyhands.table.config import TASKS, GridConfig

DEMOS_MARKER = "demos.json"  # the operator's summary, written last into a demos folder
TRANSLATE_MARKER = "report.json"  # written last by ``manyhands translate``
# progress.csv columns that turn NaN or inf when a run diverges.
WATCHED = ("mean_return", "kl", "surrogate_gain", "grad_norm", "value_mse", "log_std_mean", "step_alpha")


class StageFailed(Exception):
    """A stage that cannot give its result; ``reason`` is the one line the table and grid.json show."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def invoke(argv: list[str]) -> dict[str, Any]:
    """Run one manyhands command in-process and return the JSON it printed; its errors propagate.

    Unlike ``cli.main.main`` this keeps the exception (a UserError's message is the
    stage's reason), and the command's own output stays off the grid's progress lines.
    """
    from manyhands.cli.main import build_parser

    args = build_parser().parse_args(argv)
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = int(args.func(args) or 0)
    if code != 0:
        raise RuntimeError(f"`manyhands {argv[0]}` exited with status {code}")
    lines = buffer.getvalue().splitlines()
    # The JSON is the last thing a --json command prints; notes (tensorboard missing) may come first.
    start = next((i for i, line in enumerate(lines) if line.startswith("{")), None)
    return json.loads("\n".join(lines[start:])) if start is not None else {}


def one_line(exc: BaseException) -> str:
    """An exception as a reason: its message on one line (and its type when that is not a UserError)."""
    from manyhands.cli.main import INPUT_ERRORS
    from manyhands.cli.main import one_line as text

    return text(exc) if isinstance(exc, INPUT_ERRORS) else f"{type(exc).__name__}: {text(exc)}"


def _publish(partial: Path, final: Path) -> None:
    """Rename a complete ``partial`` folder to ``final`` (replacing a stale one), durably."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)
    fsync_path(final.parent)


# ---- 1. demos -------------------------------------------------------------------------
def record_demos(folder: Path, task: str, config: GridConfig) -> dict[str, Any]:
    """Scripted-operator demos of ``task`` into ``folder`` (``manyhands operator``)."""
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)  # a killed recording is not continued: its seeds would differ
    cli_task, obj = TASKS[task]
    argv = ["operator", "--task", cli_task, *(["--object", obj] if obj else []), "--episodes",
            str(config.demo_episodes), "--seed", str(config.demo_seed), "--out", str(partial), "--json"]
    try:
        result = invoke(argv)
    except Exception as exc:  # noqa: BLE001 -- any failure of the stage is the cell's reason
        raise StageFailed(f"operator failed: {one_line(exc)}") from None
    summary = {"episodes": int(result["episodes"]), "successes": int(result["successes"])}
    if summary["successes"] == 0:
        shutil.rmtree(partial, ignore_errors=True)
        raise StageFailed(f"0 of {summary['episodes']} operator episodes successful")
    with atomic_output(partial / DEMOS_MARKER) as tmp:
        tmp.write_text(json.dumps(summary))
    _publish(partial, folder)
    return summary


def read_demos(folder: Path) -> dict[str, Any] | None:
    """The summary of a complete demos folder (None when it is not one)."""
    try:
        return json.loads((folder / DEMOS_MARKER).read_bytes())
    except (OSError, ValueError):
        return None


# ---- 2. translation ---------------------------------------------------------------------
def translate_demos(demos: Path, folder: Path, config: GridConfig) -> dict[str, Any]:
    """Retarget ``demos`` to every hand of the grid into ``folder`` (``manyhands translate``)."""
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    argv = ["translate", str(demos), "--hands", ",".join(config.hands), "--out", str(partial), "--json"]
    if config.workers is not None:
        argv += ["--workers", str(config.workers)]
    try:
        result = invoke(argv)
    except Exception as exc:  # noqa: BLE001
        shutil.rmtree(partial, ignore_errors=True)
        raise StageFailed(f"translation failed: {one_line(exc)}") from None
    _publish(partial, folder)
    return _translation_summary(result)


def _translation_summary(report: dict[str, Any]) -> dict[str, Any]:
    """Per hand: replay-checked demos, replay success rate and the Minari dataset id."""
    datasets = {key.rsplit("|", 1)[-1]: name for key, name in report.get("datasets", {}).items()}
    hands = {}
    for hand, row in report.get("hands", {}).items():
        hands[hand] = {"demos": int(row.get("demos") or 0), "replay_success_rate": row.get("replay_success_rate"),
                       "dataset": datasets.get(hand)}
    return {"hands": hands}


def read_translation(folder: Path) -> dict[str, Any] | None:
    """The summary of a complete translation folder (None when it is not one)."""
    try:
        return _translation_summary(json.loads((folder / TRANSLATE_MARKER).read_bytes()))
    except (OSError, ValueError, AttributeError):
        return None


def demos_for(translation: dict[str, Any], hand: str, minimum: int) -> str:
    """The hand's dataset id; StageFailed when it has fewer than ``minimum`` replay-checked demos."""
    row = translation.get("hands", {}).get(hand, {})
    count = int(row.get("demos") or 0)
    if count < minimum or not row.get("dataset"):
        raise StageFailed(f"{count} demos replay-checked for {hand}, need at least {minimum} (--min-demos)")
    return row["dataset"]


# ---- 3. training ----------------------------------------------------------------------
def train_run(run_dir: Path, task: str, hand: str, algo: str, seed: int, config: GridConfig,
              dataset: str | None = None, minari_root: Path | None = None) -> dict[str, Any]:
    """Train one run into ``run_dir``, resuming from its checkpoint when it has one (``manyhands train``)."""
    from manyhands.data.minari_export import datasets_root
    from manyhands.learn.checkpoint import has_checkpoint
    from manyhands.teleop.tasks import env_id_and_kwargs

    cli_task, obj = TASKS[task]
    env_id, kwargs = env_id_and_kwargs(cli_task, obj)  # the env the demos were recorded in
    extra = {k: v for k, v in kwargs.items() if k != "object"}
    argv = ["train", "--algo", algo, "--env", env_id, "--hand", hand, "--seed", str(seed),
            "--iterations", str(config.iterations), "--trajectories-per-iter", str(config.trajectories_per_iter),
            "--checkpoint-every", str(config.checkpoint_every), "--backend", config.backend,
            "--out", str(run_dir), "--quiet"]
    argv += ["--object", obj] if obj else []
    argv += ["--env-kwargs", json.dumps(extra)] if extra else []
    argv += ["--workers", str(config.workers)] if config.workers is not None else []
    argv += ["--address", config.address] if config.address else []
    argv += ["--demos", dataset] if dataset else []
    resume = has_checkpoint(run_dir)  # else a fresh start (a run killed before its first checkpoint, too)
    resumed_from = checkpoint_iteration(run_dir) if resume else None
    argv += ["--resume"] if resume else []
    try:
        with datasets_root(minari_root):
            result = invoke(argv)
    except Exception as exc:  # noqa: BLE001
        raise StageFailed(diverged(run_dir / "progress.csv") or f"training failed: {one_line(exc)}") from None
    reason = diverged(run_dir / "progress.csv")
    if reason:
        raise StageFailed(reason)
    return {"iterations": int(result["iterations"]), "env_steps": int(result["env_steps"]),
            "resumed_from": resumed_from}


def checkpoint_iteration(run_dir: Path) -> int | None:
    """The iteration count in the newest checkpoint's manifest (None when unreadable)."""
    try:
        return int(json.loads((run_dir / "checkpoint" / "manifest.json").read_bytes())["iteration"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def diverged(progress: Path) -> str | None:
    """``training diverged: NaN kl at iteration k`` for the first non-finite logged number, else None."""
    try:
        with progress.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, csv.Error):
        return None
    for row in rows:
        for column in WATCHED:
            text = (row.get(column) or "").strip()
            try:
                value = float(text)
            except ValueError:
                continue  # empty: the algorithm does not log it
            if not math.isfinite(value):
                shown = "NaN" if math.isnan(value) else text
                return f"training diverged: {shown} {column} at iteration {row.get('iteration')}"
    return None


# ---- 4. evaluation --------------------------------------------------------------------
def evaluate_run(run_dir: Path, config: GridConfig) -> dict[str, Any]:
    """Evaluate a run over the grid's episodes into its ``eval.json`` (``manyhands eval``)."""
    argv = ["eval", str(run_dir), "--episodes", str(config.eval_episodes), "--json"]
    argv += ["--workers", str(config.workers)] if config.workers is not None else []
    try:
        result = invoke(argv)
    except Exception as exc:  # noqa: BLE001
        raise StageFailed(f"evaluation failed: {one_line(exc)}") from None
    return eval_summary(result)


def eval_summary(result: dict[str, Any]) -> dict[str, Any]:
    """What the manifest keeps of an eval.json; a note when no episode succeeded."""
    episodes = int(result["episodes"])
    successes = round(float(result["success_rate"]) * episodes)
    summary = {"success_rate": float(result["success_rate"]), "successes": successes, "episodes": episodes,
               "mean_return": float(result["mean_return"])}
    if successes == 0:
        summary["note"] = f"eval success 0/{episodes}"
    return summary


def read_eval(run_dir: Path, episodes: int) -> dict[str, Any] | None:
    """The summary of a run's eval.json when it evaluated ``episodes`` episodes (None otherwise)."""
    try:
        result = json.loads((run_dir / "eval.json").read_bytes())
        return eval_summary(result) if int(result["episodes"]) == episodes else None
    except (OSError, ValueError, KeyError, TypeError):
        return None
