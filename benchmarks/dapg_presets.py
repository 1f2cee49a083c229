"""DAPG's defaults against ``--preset mjrl`` on clean and imperfect demos, one difference at a time.

The issue behind it (#15 part 3): on 25 real human demos the defaults stayed near a
behaviour clone where mjrl's DAPG learned, and on clean scripted demos mjrl's small
demo weight learned slower. This script makes demos imperfect in a way that keeps
them physically consistent, trains every variant on the same budget, and prints a
JSON table (also ``OUT/summary.json``, ``OUT/summary.md`` and ``OUT/curves.png``).

Demo sets (from one translated Minari dataset, ``--dataset``):

* ``clean``: the dataset as it is.
* ``noisy``: each demo executed again from its recorded scene (the episode's reset
  seed) with noise on its actions, AR(1) ``e_t = rho e_(t-1) + sqrt(1 - rho^2)
  sigma xi_t`` (``--rho`` 0: white), clipped to the action range; the executed
  actions and the states they led to are the demo, failed executions kept. Like a
  human's demos the actions explain the states, but they wobble, and some miss
  (Relocate-Adroit, sigma 0.1: 27 of 50 still succeed).
* ``noisier``: the same with ``--sigma-high`` (0.2: 4 of 50 succeed): demos that
  mostly fail, whose behaviour clone does not solve the task.

Variants (each a set of ``manyhands train`` flags on top of the defaults):

* ``default``: the project's DAPG; ``mjrl``: ``--preset mjrl`` (its own budget
  overridden by this script's);
* ``weighting``: mjrl's demo weight and surrogate alone; ``bc``: mjrl's BC (log std
  and output transforms) alone; ``init_std``: mjrl's initial log std alone;
  ``baseline``: mjrl's value baseline alone; ``lambda0_0.01``: the paper's demo weight
  with mjrl's lambda0 (10x smaller than the default).

Runs are resumable: a finished run (its ``eval.json``) is kept, a partial one is
resumed from its checkpoint. Usage::

    python benchmarks/dapg_presets.py --dataset manyhands/relocate-tomato_soup_can-adroit-v0 \\
        --minari-root runs/table20/translated/relocate-tomato_soup_can/minari --out runs/presets --json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS: dict[str, list[str]] = {
    "default": [],
    "mjrl": ["--preset", "mjrl"],
    "weighting": ["--demo-weight", "mjrl", "--lambda0", "0.01", "--surrogate", "mjrl"],
    "bc": ["--bc-log-std", "demos", "--bc-transforms"],
    "init_std": ["--init-log-std", "0"],
    "baseline": ["--value-hidden", "128", "128", "--vf-features", "mjrl", "--vf-weight-decay", "1e-3"],
    "lambda0_0.01": ["--lambda0", "0.01"],
}
LAST = 20  # iterations averaged for the final training figures


def noisy_demos(dataset_id: str, sigma: float, rho: float, seed: int) -> tuple[dict[str, np.ndarray], dict]:
    """Every demo of ``dataset_id`` executed again with AR(1) action noise; the arrays of a demos .npz and stats."""
    import minari

    dataset = minari.load_dataset(dataset_id, download=False)
    env = dataset.recover_environment()
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    episodes = list(dataset.iterate_episodes())
    metadata = list(dataset.storage.get_episode_metadata([ep.id for ep in episodes]))
    observations, actions, lengths, successes, first_obs_error = [], [], [], 0, 0.0
    for episode, meta in zip(episodes, metadata):
        obs, _ = env.reset(seed=int(meta["seed"]))
        first_obs_error = max(first_obs_error, float(np.abs(obs - episode.observations[0]).max()))
        noise = np.zeros(env.action_space.shape)
        success = False
        for clean in episode.actions:
            noise = rho * noise + np.sqrt(1.0 - rho**2) * sigma * rng.standard_normal(noise.shape)
            action = np.clip(clean + noise, low, high).astype(np.float32)
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            success = bool(info.get("success", False))
            if terminated or truncated:
                break
        lengths.append(len(actions) - sum(lengths))
        successes += success
    env.close()
    arrays = {"observations": np.asarray(observations, dtype=np.float32), "actions": np.asarray(actions),
              "episode_lengths": np.asarray(lengths)}
    stats = {"episodes": len(lengths), "successful": successes, "sigma": sigma, "rho": rho, "seed": seed,
             "max_first_observation_error": first_obs_error}
    return arrays, stats


def train_and_eval(run: Path, demos: str, flags: list[str], args, minari_root: str) -> dict:
    """Train one variant into ``run`` (resumed when partial) and evaluate it; its eval.json."""
    done = run / "eval.json"
    if done.exists():
        return json.loads(done.read_text())
    env = dict(os.environ, MINARI_DATASETS_PATH=minari_root)
    cli = [sys.executable, "-m", "manyhands.cli.main"]
    argv = cli + ["train", "--algo", "dapg", "--env", args.env, "--hand", args.hand, "--object", args.object,
                  "--demos", demos, "--seed", str(args.seed), "--workers", str(args.workers), "--quiet",
                  "--out", str(run), *flags,
                  "--iterations", str(args.iterations), "--trajectories-per-iter", str(args.trajectories)]
    if (run / "config.json").exists():
        argv.append("--resume")
    started = time.perf_counter()
    subprocess.run(argv, env=env, check=True, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - started
    out = subprocess.run(cli + ["eval", str(run), "--episodes", str(args.eval_episodes), "--json"],
                         env=env, check=True, capture_output=True, text=True)
    result = json.loads(out.stdout)
    result["train_seconds_this_call"] = seconds
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(done)
    return result


def curve(run: Path) -> dict[str, list[float]]:
    """Iteration, mean training return and training success of a run's progress.csv."""
    with open(run / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {key: [float(r[key]) for r in rows] for key in ("iteration", "mean_return", "success_rate")}


def summarize(name: str, run: Path, result: dict) -> dict:
    """One row of the table: final training figures, first training success, evaluation."""
    c = curve(run)
    first = next((int(i) for i, s in zip(c["iteration"], c["success_rate"]) if s > 0), None)
    return {"run": name, "train_return_last": float(np.mean(c["mean_return"][-LAST:])),
            "train_success_last": float(np.mean(c["success_rate"][-LAST:])), "first_train_success_iteration": first,
            "eval_success": result.get("success_rate"), "eval_return": result.get("mean_return")}


def plot(rows: list[dict], runs: Path, path: Path) -> None:
    """Training return against iteration, one panel per demo set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = sorted({r["run"].split("/")[0] for r in rows})
    fig, axes = plt.subplots(1, len(sets), figsize=(6 * len(sets), 4), squeeze=False)
    for ax, demo_set in zip(axes[0], sets):
        for row in rows:
            if row["run"].startswith(demo_set + "/"):
                c = curve(runs / row["run"])
                ax.plot(c["iteration"], c["mean_return"], label=row["run"].split("/")[1])
        ax.set(title=f"{demo_set} demos", xlabel="iteration", ylabel="training return")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path.with_suffix(".tmp.png"), dpi=90)
    os.replace(path.with_suffix(".tmp.png"), path)


def main() -> int:
    """Make the demo sets, run every (demo set, variant), print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="a translated Minari dataset id")
    p.add_argument("--minari-root", required=True, help="the folder that holds it (MINARI_DATASETS_PATH)")
    p.add_argument("--out", required=True)
    p.add_argument("--env", default="manyhands/Relocate-v0")
    p.add_argument("--hand", default="adroit")
    p.add_argument("--object", default="tomato_soup_can")
    p.add_argument("--sets", default="noisy,clean,noisier", help="comma-separated: noisy, clean, noisier")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of " + ", ".join(VARIANTS))
    p.add_argument("--clean-variants", default="default,mjrl", help="the variants run on the other sets")
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--trajectories", type=int, default=20)
    p.add_argument("--sigma", type=float, default=0.1)
    p.add_argument("--sigma-high", type=float, default=0.2, help="the noisier set's sigma")
    p.add_argument("--rho", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants + args.clean_variants.split(",") if v not in VARIANTS]
    if unknown or not 0 <= args.rho < 1 or min(args.sigma, args.sigma_high) < 0:
        p.error(f"unknown variants {unknown}" if unknown else "need 0 <= rho < 1 and sigma >= 0")
    os.environ["MINARI_DATASETS_PATH"] = args.minari_root
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demo_sources = {"clean": args.dataset}
    for demo_set, sigma in (("noisy", args.sigma), ("noisier", args.sigma_high)):
        path = out / f"demos_{demo_set}.npz"
        if demo_set in args.sets.split(","):
            if not path.exists():
                arrays, stats = noisy_demos(args.dataset, sigma, args.rho, args.seed)
                np.savez(out / f"demos_{demo_set}.tmp.npz", **arrays)
                os.replace(out / f"demos_{demo_set}.tmp.npz", path)
                (out / f"demos_{demo_set}.json").write_text(json.dumps(stats, indent=1))
            demo_sources[demo_set] = str(path)
    rows = []
    for demo_set in args.sets.split(","):
        names = variants if demo_set == "noisy" else args.clean_variants.split(",")
        for variant in names:
            run = out / "runs" / demo_set / variant
            print(f"[presets] {demo_set}/{variant}", file=sys.stderr, flush=True)
            result = train_and_eval(run, demo_sources[demo_set], VARIANTS[variant], args, args.minari_root)
            rows.append(summarize(f"{demo_set}/{variant}", run, result))
    summary = {"meta": {k: v for k, v in vars(args).items() if k != "json"},
               "demo_sets": {name: json.loads((out / f"demos_{name}.json").read_text())
                             for name in ("noisy", "noisier") if (out / f"demos_{name}.json").exists()},
               "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    lines = ["| run | train return (last 20) | train success (last 20) | first train success | eval success | eval return |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['run']} | {r['train_return_last']:.0f} | {r['train_success_last']:.2f} | "
              f"{r['first_train_success_iteration']} | {r['eval_success']} | {r['eval_return']} |" for r in rows]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    plot(rows, out / "runs", out / "curves.png")
    print(json.dumps(summary, indent=1) if args.json else "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
