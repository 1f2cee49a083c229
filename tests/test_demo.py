"""The one-command demo, quick variant: every stage runs and leaves its files."""

from __future__ import annotations

import json


def test_quick_demo_runs_the_whole_pipeline(tmp_path):
    from manyhands.cli.main import main

    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    stages = summary["stages"]
    assert stages["teleop_demos"]["episodes"] == 3
    assert set(stages["translation"]["hands"]) == {"allegro", "svh", "adroit"}
    assert "train_trpo" in stages
    for name in ("customized_hand.png", "operator_view.mp4", "curves.png", "table.md"):
        assert (tmp_path / "report" / name).stat().st_size > 0
    # Every trained run is one `manyhands eval` accepts.
    for stage in ("train_dapg", "train_trpo"):
        if stage in stages:
            assert main(["eval", stages[stage]["run"], "--episodes", "1", "--json"]) == 0
