"""The loop over a grid's stages: skip what is done, resume what is partial, retry failed ones on request.

Stages run seed by seed (every cell's seed 0 first, then seed 1, ...), so a grid
stopped early already has a whole table of fewer seeds. A task's demos and
translation run before its first DAPG run (and not at all in a TRPO-only grid).

For each stage, in order:

* ``done`` in grid.json and its output on disk: skipped (one line says so);
* ``failed``: left as it is, its reason printed, unless ``retry_failed`` (a failed
  training run then starts again from nothing);
* its input stage not done (failed, or not run): not run; the table names the
  input's reason;
* otherwise it runs; a stage whose complete output is already on disk (a kill came
  after it finished and before grid.json said so) is adopted instead; a training run
  with a checkpoint resumes from it.

Every start and end of a stage rewrites grid.json; table.md and table.json are
rewritten after each evaluation, curves.png at the end.

A run may name more cells than the folder's grid has (other tasks, hands, seeds):
the grid grows, and only the named cells run. A task's translation covers every hand
of the grown grid; one made before a hand was added is made again, to all of them.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from manyhands.table import stages
from manyhands.table.config import GridConfig
from manyhands.table.manifest import (
    DONE,
    FAILED,
    Manifest,
    demos_dir,
    demos_key,
    run_dir,
    run_name,
    translate_key,
    translated_dir,
)
from manyhands.table.outputs import write_outputs


def plan(config: GridConfig) -> list[tuple[Any, ...]]:
    """The stages in the order they run: ``("demos", task)``, ``("train", task, hand, algo, seed)``..."""
    steps: list[tuple[Any, ...]] = []
    prepared: set[str] = set()
    for seed in config.seeds:
        for task in config.tasks:
            if "dapg" in config.algos and task not in prepared:
                steps += [("demos", task), ("translate", task)]
                prepared.add(task)
            for hand in config.hands:
                for algo in config.algos:
                    steps += [("train", task, hand, algo, seed), ("eval", task, hand, algo, seed)]
    return steps


class GridRun:
    """One invocation of a grid over its folder."""

    def __init__(self, manifest: Manifest, retry_failed: bool = False,
                 echo: Callable[[str], None] = lambda line: print(line, flush=True),
                 selection: GridConfig | None = None) -> None:
        self.manifest, self.retry_failed, self.echo = manifest, retry_failed, echo
        self.config, self.out = manifest.config, manifest.out
        self.selection = selection or manifest.config  # the cells this invocation runs

    # ---- one stage ----------------------------------------------------------------
    def _step(self, prefix: str, key: str, action: Callable[[], dict[str, Any]], valid: Callable[[], bool],
              upstream: str | None = None, adopt: Callable[[], dict[str, Any] | None] | None = None,
              before: Callable[[], None] | None = None) -> bool:
        """Skip, adopt or run one stage; returns whether it is done now."""
        m = self.manifest
        status = m.status(key)
        if status == DONE:
            if valid():
                self.echo(f"{prefix}: done earlier, skipped")
                return True
            self.echo(f"{prefix}: done earlier but its output is gone: running it again")
        elif status == FAILED and not self.retry_failed:
            self.echo(f"{prefix}: failed earlier: {m.record(key)['reason']} (--retry-failed runs it again)")
            return False
        if upstream is not None and m.status(upstream) != DONE:
            self.echo(f"{prefix}: not run ({upstream} {'failed' if m.status(upstream) == FAILED else 'is not done'})")
            return False
        found = adopt() if adopt is not None and status != FAILED else None
        if found is not None:
            m.finish(key, 0.0, adopted=True, **found)
            self.echo(f"{prefix}: found complete on disk, recorded")
            return True
        if before is not None:
            before()
        m.begin(key)
        start = time.perf_counter()
        try:
            values = action()
        except stages.StageFailed as exc:
            m.fail(key, exc.reason, time.perf_counter() - start)
            self.echo(f"{prefix}: FAILED after {time.perf_counter() - start:.1f} s: {exc.reason}")
            return False
        m.finish(key, time.perf_counter() - start, **values)
        self.echo(f"{prefix}: done in {time.perf_counter() - start:.1f} s{_summary(values)}")
        return True

    # ---- the stages -------------------------------------------------------------------
    def demos(self, prefix: str, task: str) -> bool:
        """The task's operator demos."""
        folder = demos_dir(self.out, task)

        def redo_translation() -> None:
            # New demos make the task's translation stale.
            self.manifest.forget(translate_key(task))
            shutil.rmtree(translated_dir(self.out, task), ignore_errors=True)

        return self._step(prefix, demos_key(task), lambda: stages.record_demos(folder, task, self.config),
                          valid=lambda: stages.read_demos(folder) is not None,
                          adopt=lambda: stages.read_demos(folder), before=redo_translation)

    def translate(self, prefix: str, task: str) -> bool:
        """The task's translation to every hand of the grid."""
        folder = translated_dir(self.out, task)
        record = self.manifest.record(translate_key(task)) if self.manifest.status(translate_key(task)) == DONE else {}
        missing = [h for h in self.config.hands if record and h not in record.get("hands", {})]
        if missing:  # the grid grew by a hand since: translate again, to every hand
            self.echo(f"{prefix}: done earlier without {', '.join(missing)}: translating again to every hand")
            self.manifest.forget(translate_key(task))
            shutil.rmtree(folder, ignore_errors=True)
        return self._step(prefix, translate_key(task),
                          lambda: stages.translate_demos(demos_dir(self.out, task), folder, self.config),
                          valid=lambda: stages.read_translation(folder) is not None, upstream=demos_key(task),
                          adopt=lambda: stages.read_translation(folder))

    def train(self, prefix: str, task: str, hand: str, algo: str, seed: int) -> bool:
        """One training run (DAPG after its demos gate)."""
        from manyhands.learn.checkpoint import has_checkpoint

        folder = run_dir(self.out, task, hand, algo, seed)
        key = f"train/{run_name(task, hand, algo, seed)}"

        def action() -> dict[str, Any]:
            dataset = root = None
            if algo == "dapg":
                root = translated_dir(self.out, task) / "minari"
                # The gate is for runs not begun: a begun one resumes whatever --min-demos says now.
                minimum = 0 if has_checkpoint(folder) else self.config.min_demos
                dataset = stages.demos_for(self.manifest.record(translate_key(task)), hand, minimum)
            return stages.train_run(folder, task, hand, algo, seed, self.config, dataset, root)

        def before() -> None:
            if self.manifest.status(key) == FAILED:  # a retried run starts from nothing
                shutil.rmtree(folder, ignore_errors=True)
            # A run that trains is evaluated anew (an eval.json there would be of another policy).
            self.manifest.forget(f"eval/{run_name(task, hand, algo, seed)}")
            (folder / "eval.json").unlink(missing_ok=True)

        return self._step(prefix, key, action, valid=lambda: has_checkpoint(folder),
                          upstream=translate_key(task) if algo == "dapg" else None, before=before)

    def evaluate(self, prefix: str, task: str, hand: str, algo: str, seed: int) -> bool:
        """One run's evaluation."""
        folder = run_dir(self.out, task, hand, algo, seed)
        name = run_name(task, hand, algo, seed)
        episodes = self.config.eval_episodes
        return self._step(prefix, f"eval/{name}", lambda: stages.evaluate_run(folder, self.config),
                          valid=lambda: stages.read_eval(folder, episodes) is not None, upstream=f"train/{name}",
                          adopt=lambda: stages.read_eval(folder, episodes))

    # ---- the whole grid -----------------------------------------------------------------
    def run(self) -> dict[str, dict[str, Any]]:
        """Every stage of the grid, then the outputs; returns each cell's status."""
        steps = plan(self.selection)
        c = self.selection
        grown = len(self.config.cells) - len(c.cells)
        self.echo(f"[table] {len(c.cells)} cells x {len(c.algos)} algorithms x {len(c.seeds)} seeds, "
                  f"{len(steps)} stages, in {self.out}" + (f" (the grid has {grown} more cells)" if grown else ""))
        started = time.perf_counter()
        for i, (kind, *names) in enumerate(steps, 1):
            shown = [*names[:3], f"seed{names[3]}"] if len(names) == 4 else names
            prefix = f"[table] {i}/{len(steps)} {kind} {' '.join(shown)}"
            if kind == "demos":
                self.demos(prefix, *names)
            elif kind == "translate":
                self.translate(prefix, *names)
            elif kind == "train":
                self.train(prefix, *names)
            elif self.evaluate(prefix, *names):
                write_outputs(self.manifest, curves=False)
        paths = write_outputs(self.manifest, curves=True)
        cells = {f"{t}/{h}": self.manifest.cell_status(t, h) for t, h in c.cells}
        counts = {s: sum(v["status"] == s for v in cells.values()) for s in ("done", "partial", "failed")}
        self.echo(f"[table] {len(cells)} cells: {counts['done']} done, {counts['failed']} failed, "
                  f"{counts['partial']} incomplete, in {time.perf_counter() - started:.1f} s; "
                  f"{paths['table_md']}, {paths['table_json']}, {paths['curves']}")
        return cells


def _summary(values: dict[str, Any]) -> str:
    """A stage's result in a few words for its progress line."""
    if "successes" in values and "episodes" in values:
        key = "success" if "success_rate" in values else "successful episodes"
        return f" ({key} {values['successes']}/{values['episodes']})"
    if "hands" in values:
        return " (" + ", ".join(f"{h} {row['demos']} demos" for h, row in values["hands"].items()) + ")"
    if "iterations" in values:
        resumed = values.get("resumed_from")
        return f" ({values['iterations']} iterations in all" + (f", resumed after {resumed})" if resumed is not None
                                                                 else ")")
    return ""


def run_grid(config: GridConfig, out: Path, retry_failed: bool = False,
             echo: Callable[[str], None] | None = None) -> dict[str, dict[str, Any]]:
    """Run (or continue) the grid ``config`` in ``out``; returns each cell's status."""
    manifest = Manifest.open(Path(out), config)
    try:
        return GridRun(manifest, retry_failed, echo or (lambda line: print(line, flush=True)), config).run()
    finally:
        manifest.close()
