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


def test_demos_see_the_held_start_pose_of_the_real_observation(tmp_path: Path, monkeypatch) -> None:
    """With ``fixed_object_pose`` (the real config) the demos' object pose is held at each episode's first frame."""
    import gymnasium as gym
    import numpy as np

    from manyhands.learn import runner

    env = gym.make("manyhands/Relocate-v0", hand="xarm6_allegro", object="tomato_soup_can")
    layout = env.unwrapped.observation_layout
    obs, actions = [], []
    for seed in (0, 1):
        o, _ = env.reset(seed=seed)
        for _ in range(6):
            obs.append(o)
            actions.append(np.zeros(env.action_space.shape, np.float32))
            o, *_ = env.step(actions[-1])
    env.close()
    obs = np.asarray(obs, np.float32)
    obs[:, layout["object_pos"]] += np.arange(len(obs))[:, None] * 0.01  # a pose that moves every frame
    demos = tmp_path / "demos.npz"
    np.savez(demos, observations=obs, actions=np.asarray(actions), episode_lengths=np.array([6, 6]))
    seen = {}

    def capture(policy, demo_obs, demo_actions, args, seed):
        seen["obs"] = demo_obs
        return []

    monkeypatch.setattr(runner, "behaviour_clone", capture)
    args = _args(tmp_path / "run", "--dr", "real", "--demos", str(demos))
    args[args.index("trpo")] = "dapg"
    assert main(args) == 0
    held = seen["obs"][:, layout["object_pos"]]
    assert np.array_equal(held[:6], np.repeat(obs[:1, layout["object_pos"]], 6, axis=0))
    assert np.array_equal(held[6:], np.repeat(obs[6:7, layout["object_pos"]], 6, axis=0))
    others = np.ones(obs.shape[1], bool)
    others[layout["object_pos"]] = others[layout["object_quat"]] = False
    assert np.array_equal(seen["obs"][:, others], obs[:, others])  # nothing else changed
