"""Data safety and bad input of training (issue 13): checkpoints that survive damage and kills,
``--resume`` that refuses contradicting flags, run configs that cannot name code, one-line errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from manyhands.cli.main import main
from manyhands.learn.demos import Demos, save_npz

CLI = [sys.executable, "-m", "manyhands.cli.main"]


def _trpo_args(out: Path, iterations: int, *extra: str) -> list[str]:
    """A tiny TRPO run on Pendulum (no demos), a checkpoint every iteration."""
    return ["train", "--algo", "trpo", "--env", "Pendulum-v1", "--max-episode-steps", "20", "--seed", "0",
            "--iterations", str(iterations), "--trajectories-per-iter", "4", "--workers", "1",
            "--checkpoint-every", "1", "--quiet", "--out", str(out), *extra]


def _policy(run: Path) -> dict[str, torch.Tensor]:
    return torch.load(run / "checkpoint" / "policy.pt", weights_only=True)


def _same_policy(a: Path, b: Path) -> bool:
    pa, pb = _policy(a), _policy(b)
    return pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "progress.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _truncate(path: Path) -> None:
    os.truncate(path, path.stat().st_size // 2)


def _one_error_line(err: str) -> str:
    """The stderr of a refused command: exactly one line, the CLI's error line."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("manyhands: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 3-iteration run, the reference of the resume tests."""
    run = tmp_path_factory.mktemp("straight") / "run"
    assert main(_trpo_args(run, 3)) == 0
    return run


@pytest.fixture()
def two_done(tmp_path: Path) -> Path:
    """A run stopped after 2 of its iterations (checkpoint/ at 2, checkpoint.prev/ at 1)."""
    run = tmp_path / "run"
    assert main(_trpo_args(run, 2)) == 0
    return run


# ---- checkpoints ------------------------------------------------------------
def test_checkpoints_carry_a_manifest_and_the_previous_one_is_kept(two_done: Path) -> None:
    import hashlib

    for name, iteration in (("checkpoint", 2), ("checkpoint.prev", 1)):
        manifest = json.loads((two_done / name / "manifest.json").read_text())
        assert manifest["iteration"] == iteration
        assert set(manifest["files"]) == {"policy.pt", "value.pt", "value_optim.pt", "state.json"}
        for file, entry in manifest["files"].items():
            data = (two_done / name / file).read_bytes()
            assert entry == {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
    assert not (two_done / "checkpoint.tmp").exists()


def test_a_truncated_newest_checkpoint_resumes_from_the_previous_one(
        two_done: Path, straight: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _truncate(two_done / "checkpoint" / "policy.pt")
    capsys.readouterr()
    assert main(["train", "--resume", "--iterations", "3", "--quiet", "--out", str(two_done)]) == 0
    warning = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(warning) == 1 and warning[0].startswith("manyhands: warning: ")
    assert "policy.pt" in warning[0] and "checkpoint.prev/" in warning[0] and "after 1 iterations" in warning[0]
    # Iteration 1 was redone (its old row dropped) and the result is the uninterrupted run's.
    assert [r["iteration"] for r in _rows(two_done)] == ["0", "1", "2"]
    assert [r["mean_return"] for r in _rows(two_done)] == [r["mean_return"] for r in _rows(straight)]
    assert _same_policy(two_done, straight)
    # The damaged folder was dropped, not rotated over the good one: both folders verify again.
    assert json.loads((two_done / "checkpoint.prev" / "state.json").read_text())["next_iteration"] == 2
    assert main(["eval", str(two_done), "--episodes", "1"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_a_save_interrupted_between_its_renames_resumes_from_the_previous_one(
        two_done: Path, straight: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    # The state a kill leaves between "checkpoint -> checkpoint.prev" and "checkpoint.tmp -> checkpoint".
    shutil.rmtree(two_done / "checkpoint")
    assert main(["train", "--resume", "--iterations", "3", "--quiet", "--out", str(two_done)]) == 0
    assert "checkpoint/ is missing" in capsys.readouterr().err
    assert _same_policy(two_done, straight)


def test_eval_falls_back_and_fails_in_one_line_when_no_checkpoint_loads(
        two_done: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _truncate(two_done / "checkpoint" / "policy.pt")
    assert main(["eval", str(two_done), "--episodes", "1", "--json"]) == 0
    captured = capsys.readouterr()
    assert "checkpoint.prev/" in captured.err and "its policy after 1 iterations" in captured.err
    assert json.loads(captured.out.splitlines()[-1])["episodes"] == 1
    _truncate(two_done / "checkpoint.prev" / "policy.pt")
    assert main(["eval", str(two_done), "--episodes", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "no usable checkpoint" in line and "checkpoint.prev/" in line


def test_checkpoints_without_a_manifest_load_unverified_and_must_still_fit(
        two_done: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # An older version's checkpoint has no manifest: it loads, with a warning, if torch loads it and it fits.
    for name in ("checkpoint", "checkpoint.prev"):
        (two_done / name / "manifest.json").unlink()
    assert main(["eval", str(two_done), "--episodes", "1"]) == 0
    assert "has no manifest.json" in capsys.readouterr().err
    torch.save({"weights": torch.zeros(3)}, two_done / "checkpoint" / "policy.pt")
    (two_done / "checkpoint.prev" / "value.pt").write_bytes(b"not a torch file")
    assert main(["train", "--resume", "--iterations", "3", "--quiet", "--out", str(two_done)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "policy.pt does not fit" in line and "value.pt does not load" in line


def test_train_resume_with_both_checkpoints_truncated_exits_2_in_one_line(two_done: Path) -> None:
    for name in ("checkpoint", "checkpoint.prev"):
        _truncate(two_done / name / "policy.pt")
    proc = subprocess.run([*CLI, "train", "--resume", "--quiet", "--out", str(two_done)],
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "no usable checkpoint" in _one_error_line(proc.stderr)


def _wait_for_rows(proc: subprocess.Popen, run: Path, rows: int, poll: float) -> None:
    """Wait (up to 2 min) until the training process ``proc`` has logged ``rows`` iterations; it must still run."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (run / "progress.csv").exists() and len(_rows(run)) >= rows:
            break
        time.sleep(poll)
    assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""


def test_kill_9_mid_run_then_resume_equals_an_uninterrupted_run(tmp_path: Path) -> None:
    iterations = 20
    killed, straight = tmp_path / "killed", tmp_path / "straight"
    proc = subprocess.Popen([*CLI, *_trpo_args(killed, iterations)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        _wait_for_rows(proc, killed, 4, poll=0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert len(_rows(killed)) < iterations  # it really was killed mid-run
    assert main(["train", "--resume", "--quiet", "--out", str(killed)]) == 0
    assert main(_trpo_args(straight, iterations)) == 0
    assert [r["iteration"] for r in _rows(killed)] == [str(i) for i in range(iterations)]
    for key in ("env_steps", "mean_return", "kl", "value_mse"):
        assert [r[key] for r in _rows(killed)] == [r[key] for r in _rows(straight)], key
    assert _same_policy(killed, straight)


def _children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from Linux's /proc")
def test_the_rollout_workers_exit_when_the_training_process_is_killed(tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = _trpo_args(run, 200)
    args[args.index("--workers") + 1] = "2"
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_for_rows(proc, run, 2, poll=0.05)
        workers = _children(proc.pid)
        assert len(workers) >= 2, workers  # the pool's workers (and the resource tracker)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    deadline = time.monotonic() + 15
    alive = workers
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [pid for pid in workers if Path(f"/proc/{pid}").exists()
                 and Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    spawned = [pid for pid in alive if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")]
    assert not spawned, f"rollout workers still running after their parent was killed: {spawned}"


# ---- --resume and the run's config ----------------------------------------------
def test_resume_refuses_flags_that_contradict_the_run(two_done: Path, capsys: pytest.CaptureFixture[str]) -> None:
    resume = ["train", "--resume", "--quiet", "--out", str(two_done)]
    for flags, named in ((["--seed", "7"], ["--seed 7 (the run has 0)"]), (["--algo", "npg"], ["--algo npg"]),
                         (["--trajectories-per-iter", "8", "--env", "MountainCarContinuous-v0"],
                          ["--trajectories-per-iter 8", "--env MountainCarContinuous-v0"]),
                         (["--env-kwargs", '{"g": 5.0}'], ["--env-kwargs g=5.0"]), (["--iterations", "1"], ["fewer"])):
        assert main([*resume, *flags]) == 2, flags
        line = _one_error_line(capsys.readouterr().err)
        assert all(n in line for n in named), line
    assert json.loads((two_done / "config.json").read_text())["iterations"] == 2  # nothing was changed
    # Flags equal to the config's, and the ones that do not change the numbers, are accepted.
    assert main([*resume, "--seed", "0", "--algo", "trpo", "--iterations", "3", "--workers", "1",
                 "--checkpoint-every", "2"]) == 0
    config = json.loads((two_done / "config.json").read_text())
    assert config["iterations"] == 3 and config["checkpoint_every"] == 2 and config["seed"] == 0


def _evil_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A module whose import leaves a mark: the proof that a config.json could not run it."""
    marker = tmp_path / "imported"
    (tmp_path / "mh_evil_probe.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\nThing = object\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return marker


@pytest.mark.parametrize("env_id", ["os:system", "mh_evil_probe:Thing", "manyhands.sim.env:RelocateEnv"])
def test_a_config_json_cannot_make_gymnasium_import_a_module(
        two_done: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        env_id: str) -> None:
    marker = _evil_module(tmp_path, monkeypatch)
    config = json.loads((two_done / "config.json").read_text())
    config["env"]["env_id"] = env_id
    (two_done / "config.json").write_text(json.dumps(config))
    for argv in (["eval", str(two_done), "--episodes", "1"], ["train", "--resume", "--quiet", "--out", str(two_done)],
                 ["report", str(two_done), "--out", str(tmp_path / "report")]):
        assert main(argv) == 2, argv
        line = _one_error_line(capsys.readouterr().err)
        assert "config.json" in line and "module:Env" in line
    assert not marker.exists() and "mh_evil_probe" not in sys.modules
    assert not (tmp_path / "report").exists()
    # Nor from the command line.
    assert main(_trpo_args(tmp_path / "new", 1, "--env", "mh_evil_probe:Thing")) == 2
    assert not marker.exists() and not (tmp_path / "new").exists()


@pytest.mark.parametrize(("edit", "named"), [
    (lambda c: c.update(seed="zero"), "seed"),
    (lambda c: c.update(iterations=-1), "iterations"),
    (lambda c: c.update(hidden=[32, 0]), "hidden"),
    (lambda c: c.update(backend="threads"), "backend"),
    (lambda c: c["algo_args"].update(max_kl="big"), "algo_args.max_kl"),
    (lambda c: c["algo_args"].update(nonsense=1), "nonsense"),
    (lambda c: c["env"].update(kwargs=[1, 2]), "kwargs"),
    (lambda c: c["env"].update(max_episode_steps=0), "max_episode_steps"),
    (lambda c: c["env"].update(env_id="NoSuchEnv-v9"), "NoSuchEnv-v9"),
    (lambda c: c.pop("seed"), "seed"),
])
def test_an_invalid_config_json_is_refused_naming_the_file_and_field(
        two_done: Path, capsys: pytest.CaptureFixture[str], edit, named: str) -> None:
    config = json.loads((two_done / "config.json").read_text())
    edit(config)
    (two_done / "config.json").write_text(json.dumps(config))
    assert main(["eval", str(two_done), "--episodes", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(two_done / "config.json") in line and named in line, line


# A config.json as written before the format key (format 1), by the code of issue 13.
FORMAT_1_CONFIG = """\
{
 "algo": "dapg",
 "env": {
  "env_id": "Pendulum-v1",
  "kwargs": {},
  "max_episode_steps": 20,
  "fix_adroit_reward": true
 },
 "out": "runs/pendulum_dapg_0",
 "demos": "demos.npz",
 "num_demos": null,
 "seed": 0,
 "iterations": 3,
 "trajectories_per_iter": 4,
 "workers": 1,
 "backend": "local",
 "address": null,
 "checkpoint_every": 5,
 "bc": {
  "epochs": 5,
  "batch_size": 32,
  "lr": 0.001
 },
 "algo_args": {
  "gamma": 0.995,
  "gae_lambda": 0.97,
  "step_size": 0.05,
  "cg_iters": 10,
  "cg_damping": 0.0001,
  "fisher_subsample": 1,
  "vf_epochs": 2,
  "vf_batch_size": 64,
  "vf_lr": 0.001,
  "lambda0": 0.1,
  "lambda1": 0.95
 },
 "hidden": [
  32,
  32
 ],
 "label": "",
 "task": "Pendulum",
 "hand": "-",
 "run_name": "Pendulum__-__dapg__0"
}
"""


def test_a_format_1_config_json_still_loads_with_the_defaults_it_ran_with(tmp_path: Path) -> None:
    from manyhands.learn.config import TrainConfig, load_config

    (tmp_path / "config.json").write_text(FORMAT_1_CONFIG)
    config = load_config(tmp_path)
    assert config.algo == "dapg" and config.algo_args.lambda0 == 0.1 and config.hidden == (32, 32)
    # The fields added since take the defaults those runs used.
    assert (config.init_log_std, config.bc.log_std, config.algo_args.demo_weight) == (-0.5, "init", "paper")
    # envs_per_worker's default changed with format 3: an older run gets the 1 it ran with.
    assert config.envs_per_worker == 1
    written = config.to_dict()
    assert written["format"] == 4 and TrainConfig.from_dict(written) == config
    old = json.loads(FORMAT_1_CONFIG)
    assert {k: v for k, v in written.items() if k in old and k != "out"} == {
        k: v for k, v in old.items() if k not in ("out", "bc", "algo_args", "env")} | {
        "bc": {**old["bc"], "log_std": "init", "transforms": False},
        "algo_args": {**old["algo_args"], "demo_weight": "paper", "vf_weight_decay": 0.0, "vf_features": "normalized",
                      "surrogate": "paper"},
        "env": {**old["env"], "domain_randomization": None}}


def test_a_config_json_of_a_newer_format_is_refused(tmp_path: Path) -> None:
    from manyhands.errors import UserError
    from manyhands.learn.config import load_config

    (tmp_path / "config.json").write_text(json.dumps({**json.loads(FORMAT_1_CONFIG), "format": 5}))
    with pytest.raises(UserError, match="format 5"):
        load_config(tmp_path)


# ---- bad input: exit 2, one line ---------------------------------------------------
def _demo_files(tmp_path: Path) -> dict[str, Path]:
    """A text file named .h5 and .npz, a corrupt HDF5 file, an NPZ without the arrays."""
    files = {"text_h5": tmp_path / "x.h5", "text_npz": tmp_path / "x.npz", "corrupt_h5": tmp_path / "c.h5",
             "wrong_npz": tmp_path / "w.npz"}
    files["text_h5"].write_text("hello\n")
    files["text_npz"].write_text("hello\n")
    files["corrupt_h5"].write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(64))
    np.savez(files["wrong_npz"], something=np.zeros(3))
    return files


BAD_INPUT = {
    "unregistered env": lambda t, run: _trpo_args(t / "o", 1, "--env", "NoSuchEnv-v9"),
    "unknown env kwarg": lambda t, run: _trpo_args(t / "o", 1, "--env-kwargs", '{"bogus": 1}'),
    "env kwargs not an object": lambda t, run: _trpo_args(t / "o", 1, "--env-kwargs", "[1]"),
    "env kwargs not JSON": lambda t, run: _trpo_args(t / "o", 1, "--env-kwargs", "{bogus"),
    "negative iterations": lambda t, run: _trpo_args(t / "o", 1, "--iterations", "-1"),
    "zero workers": lambda t, run: _trpo_args(t / "o", 1, "--workers", "0"),
    "zero max episode steps": lambda t, run: _trpo_args(t / "o", 1, "--max-episode-steps", "0"),
    "text file as demos .h5": lambda t, run: _dapg(t, _demo_files(t)["text_h5"]),
    "text file as demos .npz": lambda t, run: _dapg(t, _demo_files(t)["text_npz"]),
    "corrupt HDF5 demos": lambda t, run: _dapg(t, _demo_files(t)["corrupt_h5"]),
    "NPZ without the arrays": lambda t, run: _dapg(t, _demo_files(t)["wrong_npz"]),
    "missing demos file": lambda t, run: _dapg(t, t / "missing.npz"),
    "unknown Minari id": lambda t, run: _dapg(t, "nobody/nothing-v0"),
    "resume of nothing": lambda t, run: ["train", "--resume", "--out", str(t / "nothing")],
    "eval of a folder that is not a run": lambda t, run: ["eval", str(t)],
    "eval of a missing folder": lambda t, run: ["eval", str(t / "missing")],
    "eval of zero episodes": lambda t, run: ["eval", str(run), "--episodes", "0"],
    "eval with zero workers": lambda t, run: ["eval", str(run), "--workers", "0"],
    "report of a folder that is not a run": lambda t, run: ["report", str(run), str(t), "--out", str(t / "r")],
    "report of a run without progress": lambda t, run: ["report", str(_no_progress(t, run)), "--out", str(t / "r")],
    "ablate with a negative scale": lambda t, run: _ablate(t, "friction", "1", "-1"),
    "ablate with a fractional demo count": lambda t, run: _ablate(t, "num_demos", "2.5"),
    "ablate with an env that lacks the factor": lambda t, run: _ablate(t, "friction", "2"),
}


def _dapg(tmp_path: Path, demos: Path | str) -> list[str]:
    return ["train", "--algo", "dapg", "--env", "Pendulum-v1", "--demos", str(demos), "--iterations", "1",
            "--quiet", "--out", str(tmp_path / "o")]


def _ablate(tmp_path: Path, factor: str, *values: str) -> list[str]:
    demos = tmp_path / "d.npz"
    obs = np.zeros((10, 3), np.float32)
    save_npz(demos, Demos([(obs, np.zeros((10, 1), np.float32))] * 2))
    return ["ablate", "--factor", factor, "--values", *values, "--seeds", "0", "--env", "Pendulum-v1",
            "--object", "", "--hand", "", "--demos", str(demos), "--max-episode-steps", "5", "--iterations", "1",
            "--trajectories-per-iter", "2", "--workers", "1", "--quiet", "--out", str(tmp_path / "o")]


def _no_progress(tmp_path: Path, run: Path) -> Path:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    (copy / "progress.csv").unlink()
    return copy


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_exits_2_with_one_line(
        case: str, straight: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    argv = BAD_INPUT[case](tmp_path, straight)
    capsys.readouterr()
    assert main(argv) == 2
    _one_error_line(capsys.readouterr().err)
    # Nothing half-made is left behind: no run folder, no report folder.
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("config.json"))
    assert not (tmp_path / "r").exists()


def test_the_cli_prints_bad_input_without_a_traceback(tmp_path: Path) -> None:
    proc = subprocess.run([*CLI, *_trpo_args(tmp_path / "o", 1, "--env-kwargs", '{"bogus": 1}')],
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "bogus" in _one_error_line(proc.stderr)


def test_eval_json_and_report_are_written_whole(straight: Path, tmp_path: Path) -> None:
    assert main(["eval", str(straight), "--episodes", "1", "--json"]) == 0
    assert json.loads((straight / "eval.json").read_text())["episodes"] == 1
    assert main(["report", str(straight), "--out", str(tmp_path / "r")]) == 0
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["curves.png", "table.json", "table.md"]
    assert not [p for p in straight.iterdir() if ".tmp" in p.name]


# ---- the CLI's optional command groups -----------------------------------------------
def test_a_group_whose_optional_dependency_is_missing_is_left_out_with_a_note(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from manyhands.cli import main as cli

    monkeypatch.setattr(cli, "installed", lambda name: name != "torch")
    parser = cli.build_parser()
    assert "train, eval, report, ablate need torch: pip install 'manyhands[learn]'" in " ".join(
        parser.format_help().split())
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--out", "x"])
    assert "invalid choice: 'train'" in capsys.readouterr().err
    assert "hands" in parser.parse_args(["hands", "list"]).command


def test_a_missing_manyhands_module_breaks_the_cli_instead_of_hiding_a_group(monkeypatch: pytest.MonkeyPatch) -> None:
    from manyhands.cli import main as cli

    monkeypatch.setattr(cli, "GROUPS", (*cli.GROUPS, cli.Group("manyhands.cli.no_such_group")))
    with pytest.raises(ModuleNotFoundError, match="no_such_group"):
        cli.build_parser()


def test_each_group_declares_the_commands_it_registers_and_a_command_imports_only_its_group() -> None:
    import argparse
    import importlib
    import subprocess
    import sys

    from manyhands.cli import main as cli

    for group in cli.GROUPS:
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(group.module).register(sub)
        assert tuple(sub.choices) == group.commands, group.module
    # `hands list` must not pay for torch (the learning groups import it to build their flags).
    code = ("import sys; from manyhands.cli.main import main; main(['hands', 'list']); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False"
