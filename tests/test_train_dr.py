"""``manyhands train --dr``: the run's env is built with the domain randomization, which its config.json keeps."""

from __future__ import annotations

import json
from pathlib import Path

from manyhands.cli.main import main
from manyhands.learn.config import load_config
from manyhands.sim.randomization import load_dr
from manyhands.sim.wrappers import DomainRandomizationWrapper


def _args(out: Path, *extra: str) -> list[str]:
    """A one-iteration TRPO run on Relocate with the xArm6 + Allegro (the real robot's hand)."""
    return ["train", "--algo", "trpo", "--env", "manyhands/Relocate-v0", "--hand", "xarm6_allegro",
            "--object", "tomato_soup_can", "--max-episode-steps", "10", "--iterations", "1",
            "--trajectories-per-iter", "2", "--workers", "1", "--quiet", "--out", str(out), *extra]


def test_dr_reaches_the_env_and_the_run_config(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(_args(run, "--dr", "real")) == 0
    config = load_config(run)
    saved = json.loads((run / "config.json").read_text())["env"]["domain_randomization"]
    assert saved == load_dr("real").to_dict() == config.env.domain_randomization
    env = config.env.make()
    try:
        wrappers = []
        inner = env
        while hasattr(inner, "env"):
            wrappers.append(type(inner))
            inner = inner.env
        assert DomainRandomizationWrapper in wrappers
        assert inner.fixed_object_pose  # the real config's observation: the pose held from the start
    finally:
        env.close()


def test_resume_refuses_another_dr_and_a_contradicting_env_kwarg(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    assert main(_args(run, "--dr", "real")) == 0
    bad = tmp_path / "other.yaml"
    bad.write_text("object_friction_scale: [0.9, 1.1]\n")
    capsys.readouterr()
    assert main(["train", "--resume", "--iterations", "2", "--dr", str(bad), "--quiet", "--out", str(run)]) == 2
    assert "--dr" in capsys.readouterr().err
    assert main(_args(tmp_path / "x", "--dr", "real", "--env-kwargs", '{"object_friction_scale": 3.0}')) == 2
    assert "contradicts the domain randomization" in capsys.readouterr().err
