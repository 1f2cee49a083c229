"""``manyhands table``: the Table II grid end to end on tiny grids -- skip, resume, fail with a reason, retry."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from manyhands.cli.main import main

TASK = "relocate-tomato_soup_can"
# Every stage, in seconds: 3 operator episodes, 2 iterations of 2 trajectories, 2 evaluation episodes.
TINY = ["--quick", "--tasks", TASK, "--workers", "1", "--iterations", "2", "--trajectories-per-iter", "2"]


def _grid(out: Path) -> dict:
    return json.loads((out / "grid.json").read_text())


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "progress.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _mtimes(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}


# ---- input ------------------------------------------------------------------------------
@pytest.mark.parametrize("flags, message", [
    (["--tasks", "relocate-banana"], "unknown task(s) 'relocate-banana'"),
    (["--hands", "adroit,customized"], "unknown hand(s) 'customized'"),
    (["--algos", "dapg,npg"], "unknown algo(s) 'npg'"),
    (["--seeds", "0", "0"], "--seeds repeats a seed"),
    (["--iterations", "0"], "--iterations must be an integer >= 1"),
    (["--address", "ray://head:10001"], "--address needs --backend ray"),
])
def test_bad_grid_flags_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str],
                                            message: str) -> None:
    out = tmp_path / "grid"
    assert main(["table", *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()  # nothing is written for a refused grid


def test_a_folder_that_is_not_a_grid_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["table", *TINY, "--out", str(tmp_path)]) == 2
    assert "not a grid" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


# ---- pure parts ------------------------------------------------------------------------
def test_divergence_names_the_first_non_finite_number(tmp_path: Path) -> None:
    from manyhands.table.stages import diverged

    progress = tmp_path / "progress.csv"
    progress.write_text("iteration,mean_return,kl,demo_weight\n0,1.5,0.01,\n1,2.0,nan,\n2,nan,nan,\n")
    assert diverged(progress) == "training diverged: NaN kl at iteration 1"
    progress.write_text("iteration,mean_return,kl,demo_weight\n0,1.5,0.01,\n1,-inf,0.02,\n")
    assert diverged(progress) == "training diverged: -inf mean_return at iteration 1"
    progress.write_text("iteration,mean_return,kl,demo_weight\n0,1.5,0.01,\n")
    assert diverged(progress) is None


def _algo(mean: float | None, paper: float | None = None, pending: bool = False) -> dict:
    return {"mean": mean, "pending": [0] if pending else [], "paper": None if paper is None else {"mean": paper}}


def test_the_floor_needs_the_papers_dapg_and_a_win_over_trpo() -> None:
    from manyhands.table.outputs import floor_check

    assert floor_check({"dapg": _algo(96.0, 95.0), "trpo": _algo(40.0)})["status"] == "met"
    assert floor_check({"dapg": _algo(95.0, 95.0), "trpo": _algo(94.0)})["status"] == "met"  # >= the paper
    missed = floor_check({"dapg": _algo(90.0, 95.0), "trpo": _algo(40.0)})
    assert missed == {"status": "missed", "why": "DAPG 90.0 < paper 95.0"}
    assert floor_check({"dapg": _algo(0.0, 0.0), "trpo": _algo(0.0)})["why"] == "DAPG 0.0 <= TRPO 0.0"
    assert floor_check({"dapg": _algo(None, 95.0), "trpo": _algo(40.0)})["why"] == "DAPG failed"
    assert floor_check({"dapg": _algo(99.0, 95.0), "trpo": _algo(None, pending=True)})["status"] == "pending"
    assert floor_check({"dapg": _algo(99.0, None), "trpo": _algo(40.0)})["status"] == "n/a"  # a hand not in the paper
    assert floor_check({"trpo": _algo(40.0)})["status"] == "n/a"


# ---- one cell, in-process -----------------------------------------------------------------
def test_a_failing_cell_says_why_and_a_half_done_grid_resumes(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "grid"
    flags = [*TINY, "--hands", "adroit", "--out", str(out)]
    # 1. DAPG's demos gate fails the cell (3 operator episodes, 1000 needed); TRPO still runs.
    assert main(["table", *flags, "--min-demos", "1000"]) == 1
    first = capsys.readouterr().out
    grid = _grid(out)
    dapg, trpo = f"{TASK}/adroit/dapg/seed0", f"{TASK}/adroit/trpo/seed0"
    reason = grid["stages"][f"train/{dapg}"]["reason"]
    assert grid["stages"][f"train/{dapg}"]["status"] == "failed"
    assert reason.endswith("demos replay-checked for adroit, need at least 1000 (--min-demos)"), reason
    assert f"eval/{dapg}" not in grid["stages"]  # a stage whose input failed does not run
    assert grid["cells"][f"{TASK}/adroit"] == {"status": "failed", "reasons": [f"train/{dapg}: {reason}"]}
    assert "FAILED after" in first and reason in first
    assert reason in (out / "table.md").read_text()
    cell = json.loads((out / "table.json").read_text())["cells"][0]
    assert cell["algos"]["dapg"]["failed"] == {"0": reason} and cell["floor"]["why"] == "DAPG failed"
    assert cell["algos"]["trpo"]["n"] == 1 and cell["algos"]["trpo"]["paper"] == {"mean": 41.7, "std": 30.3}

    # 2. The same command again: every stage skipped, the failure kept (no --retry-failed).
    demos = out / "demos" / TASK
    before = _mtimes(demos)
    assert main(["table", *flags, "--min-demos", "1000"]) == 1
    again = _grid(out)
    assert _mtimes(demos) == before
    assert {k: v["finished"] for k, v in again["stages"].items()} == {k: v["finished"]
                                                                       for k, v in grid["stages"].items()}
    assert "failed earlier" in capsys.readouterr().out

    # 3. Another budget for this folder is refused in one line, naming the flag.
    assert main(["table", *flags, "--iterations", "3"]) == 2
    assert "--iterations 3 (the grid has 2)" in capsys.readouterr().err

    # 4. Half done: roll the TRPO run back to its checkpoint after iteration 1, as a kill would leave it.
    run = out / "runs" / TASK / "adroit" / "trpo_seed0"
    rows = _rows(run)
    assert [r["iteration"] for r in rows] == ["0", "1"]
    shutil.rmtree(run / "checkpoint")
    (run / "checkpoint.prev").rename(run / "checkpoint")  # eval.json stays: it is of the policy rolled back
    manifest = _grid(out)
    manifest["stages"][f"train/{trpo}"] = {"status": "partial", "started": "then"}
    del manifest["stages"][f"eval/{trpo}"]
    (out / "grid.json").write_text(json.dumps(manifest))

    # 5. --retry-failed (the gate now at 1 demo): DAPG runs, TRPO resumes after iteration 1 and is re-evaluated.
    assert main(["table", *flags, "--retry-failed", "--min-demos", "1"]) == 0
    done = _grid(out)
    assert all(v["status"] == "done" for v in done["stages"].values()), done["stages"]
    assert done["stages"][f"train/{trpo}"]["resumed_from"] == 1
    assert done["stages"][f"train/{dapg}"]["resumed_from"] is None
    assert "adopted" not in done["stages"][f"eval/{trpo}"]  # evaluated again, not the stale eval.json
    resumed = _rows(run)
    assert [r["iteration"] for r in resumed] == ["0", "1"]
    assert resumed[0] == rows[0]  # kept as logged
    assert resumed[1]["mean_return"] == rows[1]["mean_return"]  # redone: the same rollouts (seed, iteration)
    assert _mtimes(demos) == before
    table = json.loads((out / "table.json").read_text())["cells"][0]
    assert table["status"] == "done" and table["algos"]["dapg"]["n"] == 1
    assert table["floor"]["status"] in ("met", "missed")
    assert "failed" not in (out / "table.md").read_text().split("\n\n")[2]
    assert (out / "curves.png").stat().st_size > 0


def test_a_grid_grows_by_the_cells_a_later_run_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "grid"
    flags = [*TINY, "--algos", "dapg", "--out", str(out)]
    assert main(["table", *flags, "--hands", "adroit"]) == 0
    adroit_run = out / "runs" / TASK / "adroit" / "dapg_seed0"
    adroit_files = _mtimes(adroit_run)
    first = _grid(out)
    assert sorted(first["stages"][f"translate/{TASK}"]["hands"]) == ["adroit"]
    capsys.readouterr()

    # Another hand, same budget: only the new cell trains; the translation is made again for both hands.
    assert main(["table", *flags, "--hands", "allegro"]) == 0
    printed = capsys.readouterr().out
    assert "the grid has 1 more cells" in printed and "done earlier without allegro" in printed
    grid = _grid(out)
    assert grid["config"]["hands"] == ["adroit", "allegro"]
    assert sorted(grid["stages"][f"translate/{TASK}"]["hands"]) == ["adroit", "allegro"]
    assert grid["stages"][f"train/{TASK}/adroit/dapg/seed0"] == first["stages"][f"train/{TASK}/adroit/dapg/seed0"]
    assert _mtimes(adroit_run) == adroit_files  # the earlier cell was not trained again
    assert grid["stages"][f"demos/{TASK}"] == first["stages"][f"demos/{TASK}"]
    table = json.loads((out / "table.json").read_text())
    assert [(c["hand"], c["status"]) for c in table["cells"]] == [("adroit", "done"), ("allegro", "done")]

    # A third run of the first hand alone: nothing to do, and the table keeps both cells.
    assert main(["table", *flags, "--hands", "adroit"]) == 0
    assert "translating again" not in capsys.readouterr().out
    assert len(json.loads((out / "table.json").read_text())["cells"]) == 2


# ---- two cells, killed and continued --------------------------------------------------
def _killable_run(out: Path, iterations: int) -> Path | None:
    """A training run with a checkpoint but not finished, while grid.json says it is partial."""
    try:
        stages = json.loads((out / "grid.json").read_text())["stages"]
    except (OSError, ValueError):
        return None
    for key, record in stages.items():
        if key.startswith("train/") and record["status"] == "partial":
            task, hand, algo, seed = key.split("/")[1:]
            run = out / "runs" / task / hand / f"{algo}_{seed}"
            try:
                done = json.loads((run / "checkpoint" / "manifest.json").read_text())["iteration"]
            except (OSError, ValueError):
                return None
            if 1 <= done < iterations:
                return run
    return None


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_a_grid_killed_mid_training_continues_where_it_stopped(tmp_path: Path) -> None:
    out = tmp_path / "grid"
    iterations = 4
    flags = ["table", "--quick", "--tasks", TASK, "--hands", "adroit,allegro", "--workers", "1",
             "--iterations", str(iterations), "--trajectories-per-iter", "2", "--out", str(out)]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    child = subprocess.Popen([sys.executable, "-m", "manyhands.cli.main", *flags], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    killed = None
    try:
        deadline = time.monotonic() + 240
        while killed is None and child.poll() is None and time.monotonic() < deadline:
            killed = _killable_run(out, iterations)
            if killed is None:
                time.sleep(0.02)
        assert killed is not None, "no training run was caught between its first checkpoint and its end"
        os.kill(child.pid, signal.SIGKILL)
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=30)
    grid = _grid(out)
    assert any(v["status"] == "partial" for v in grid["cells"].values())  # the grid was not done
    demos = out / "demos" / TASK
    demos_before = _mtimes(demos)
    demos_finished = grid["stages"][f"demos/{TASK}"]["finished"]

    assert main(flags) == 0
    grid = _grid(out)
    assert all(v["status"] == "done" for v in grid["stages"].values()), grid["stages"]
    assert all(v == {"status": "done", "reasons": []} for v in grid["cells"].values()), grid["cells"]
    assert _mtimes(demos) == demos_before and grid["stages"][f"demos/{TASK}"]["finished"] == demos_finished
    hand, name = killed.parent.name, killed.name
    record = grid["stages"][f"train/{TASK}/{hand}/{name.replace('_seed', '/seed')}"]
    assert record["resumed_from"] is not None and 1 <= record["resumed_from"] < iterations
    assert [int(r["iteration"]) for r in _rows(killed)] == list(range(iterations))  # continuous, no repeats
    table = json.loads((out / "table.json").read_text())
    assert [(c["hand"], c["status"]) for c in table["cells"]] == [("adroit", "done"), ("allegro", "done")]
    assert all(c["algos"][a]["n"] == 1 for c in table["cells"] for a in ("dapg", "trpo"))
    assert "| relocate-tomato_soup_can | allegro |" in (out / "table.md").read_text()
    assert (out / "curves.png").stat().st_size > 0
