"""The one-command demo, quick variant: every stage runs and leaves its files."""

from __future__ import annotations

import csv
import json
from pathlib import Path


def test_quick_demo_runs_the_whole_pipeline(tmp_path):
    from manyhands.cli.main import main

    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    stages = summary["stages"]
    assert stages["teleop_demos"]["episodes"] == 3
    hands = stages["translation"]["hands"]
    assert set(hands) == {"allegro", "svh", "adroit"}
    for name in ("customized_hand.png", "operator_view.mp4", "curves.png", "table.md", "policy.mp4"):
        assert (tmp_path / "report" / name).stat().st_size > 0
    # The learning stage runs: the demo skips DAPG (printing a line) when no Adroit demo
    # passes the replay check, and that must fail here, not leave a TRPO-only report.
    assert hands["adroit"]["demos"] >= 1, hands
    assert {"train_dapg", "train_trpo"} <= set(stages), sorted(stages)
    demo_weight = {}
    for stage in ("train_dapg", "train_trpo"):
        run = Path(stages[stage]["run"])
        assert main(["eval", str(run), "--episodes", "1", "--json"]) == 0  # a run `manyhands eval` accepts
        rows = list(csv.DictReader((run / "progress.csv").open()))
        demo_weight[stage] = rows[0]["demo_weight"]
    # DAPG's update carried the demonstration term; TRPO, the baseline, had none.
    assert float(demo_weight["train_dapg"]) > 0.0 and demo_weight["train_trpo"] == "", demo_weight
    table = (tmp_path / "report" / "table.md").read_text()
    assert "adroit DAPG" in table and "adroit RL" in table, table  # the report has both columns
