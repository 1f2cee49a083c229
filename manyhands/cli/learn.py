"""``manyhands train | eval | report | ablate``: policy learning from demonstrations (DAPG) and the RL baseline.

Examples::

    manyhands train --algo dapg --env manyhands/Relocate-v0 --object tomato_soup_can --hand adroit \\
        --demos demos.npz --seed 0 --iterations 100 --out runs/relocate_dapg_0
    manyhands train --resume --out runs/relocate_dapg_0          # after a kill
    manyhands eval runs/relocate_dapg_0 --episodes 100 --json
    manyhands report runs/* --out reports/main
    manyhands ablate --factor friction --values 0.5 1 2 --demos demos.npz --out runs/ablate_friction
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields, replace
from pathlib import Path

# The paper's ablations on Relocate, as env keyword arguments (pd scales kp and kd together).
ABLATION_DEFAULTS: dict[str, tuple[float, ...]] = {
    "friction": (0.5, 1.0, 2.0),
    "density": (0.5, 1.0, 2.0),
    "pd": (0.5, 1.0, 2.0),
    "num_demos": (10, 20, 30, 50),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train``, ``eval``, ``report`` and ``ablate`` commands."""
    p = subparsers.add_parser("train", help="train a policy (dapg, trpo, npg or bc) on a Gymnasium env")
    _add_train_args(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.set_defaults(func=_train)

    p = subparsers.add_parser("eval", help="success rate and return of a trained policy")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--stochastic", action="store_true", help="sample actions (default: the mean action)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_eval)

    p = subparsers.add_parser("report", help="learning curves (PNG) and the Table II success table")
    p.add_argument("run_dirs", type=Path, nargs="+")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--by", choices=("algo", "label"), default="algo", help="what separates curves in a panel")
    p.set_defaults(func=_report)

    p = subparsers.add_parser("ablate", help="the paper's ablations on Relocate: friction, density, pd, num_demos")
    _add_train_args(p, ablation=True)
    p.add_argument("--factor", choices=tuple(ABLATION_DEFAULTS), required=True)
    p.add_argument("--values", type=float, nargs="+", help="scales (or demo counts); default: "
                   + "; ".join(f"{k} {' '.join(map(str, v))}" for k, v in ABLATION_DEFAULTS.items()))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.set_defaults(func=_ablate)


def _add_train_args(p: argparse.ArgumentParser, ablation: bool = False) -> None:
    """Arguments shared by train and ablate."""
    p.add_argument("--algo", choices=("dapg", "trpo", "npg", "bc"), default="dapg")
    p.add_argument("--env", default="manyhands/Relocate-v0", help="any Gymnasium id")
    p.add_argument("--object", default="tomato_soup_can" if ablation else None,
                   help="object of the task (manyhands Relocate)")
    # The paper's ablations use the Schunk SVH hand.
    p.add_argument("--hand", default="svh" if ablation else None, help="robot hand (manyhands envs)")
    p.add_argument("--env-kwargs", default="{}", help="more gymnasium.make keyword arguments, as JSON")
    p.add_argument("--max-episode-steps", type=int, help="override the env's horizon")
    p.add_argument("--no-adroit-reward-fix", action="store_true",
                   help="keep gymnasium-robotics' Adroit v1 reward sign bug (see manyhands.learn.envs)")
    p.add_argument("--demos", help="Minari dataset id, .npz or .h5 of observations/actions")
    p.add_argument("--num-demos", type=int, help="use only the first N demo episodes")
    if not ablation:
        p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=None, help="policy updates (default 100)")
    p.add_argument("--trajectories-per-iter", type=int, default=200)
    p.add_argument("--workers", type=int, help="rollout processes (default: one per CPU core)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--address", help="Ray cluster address (ray backend)")
    p.add_argument("--checkpoint-every", type=int, default=5)
    p.add_argument("--bc-epochs", type=int, default=5)
    p.add_argument("--lambda0", type=float, default=0.1)
    p.add_argument("--lambda1", type=float, default=0.95)
    p.add_argument("--step-size", type=float, default=0.05, help="NPG normalized step (dapg, npg)")
    p.add_argument("--max-kl", type=float, default=0.01, help="TRPO trust region")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _config_from_args(args: argparse.Namespace, seed: int):
    """A TrainConfig from the parsed arguments."""
    from manyhands.learn.bc import BCArgs
    from manyhands.learn.envs import EnvSpec
    from manyhands.learn.runner import _ARGS_CLASS, TrainConfig

    kwargs = json.loads(args.env_kwargs)
    if args.object:
        kwargs["object"] = args.object
    if args.hand:
        kwargs["hand"] = args.hand
    spec = EnvSpec(args.env, kwargs, args.max_episode_steps, not args.no_adroit_reward_fix)
    args_class = _ARGS_CLASS[args.algo]
    wanted = {"lambda0": args.lambda0, "lambda1": args.lambda1, "step_size": args.step_size, "max_kl": args.max_kl}
    names = {f.name for f in fields(args_class)}
    algo_args = args_class(**{k: v for k, v in wanted.items() if k in names})
    return TrainConfig(
        algo=args.algo, env=spec, out=args.out, demos=args.demos, num_demos=args.num_demos, seed=seed,
        iterations=100 if args.iterations is None else args.iterations,
        trajectories_per_iter=args.trajectories_per_iter, workers=args.workers, backend=args.backend,
        address=args.address, checkpoint_every=args.checkpoint_every, bc=BCArgs(epochs=args.bc_epochs),
        algo_args=algo_args,
    )


def _train(args: argparse.Namespace) -> int:
    """Run or resume ``manyhands train``."""
    from manyhands.learn.runner import load_config, train

    if args.resume:
        # The run directory's config is the truth; only --iterations may change (to extend a run).
        config = load_config(args.out)
        if args.iterations is not None:
            config = replace(config, iterations=args.iterations)
    else:
        config = _config_from_args(args, args.seed)
    state = train(config, resume=args.resume, progress=not args.quiet)
    print(json.dumps({"run": str(args.out), "iterations": state["next_iteration"], "env_steps": state["env_steps"]}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    """``manyhands eval``: evaluate and store eval.json in the run."""
    from manyhands.learn.evaluate import evaluate, write_eval

    result = evaluate(args.run_dir, args.episodes, not args.stochastic, args.workers)
    write_eval(args.run_dir, result)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['task']} ({result['hand']}, {result['algo']}): success {100 * result['success_rate']:.1f}% "
              f"return {result['mean_return']:.2f} over {result['episodes']} episodes")
    return 0


def _report(args: argparse.Namespace) -> int:
    """``manyhands report``."""
    from manyhands.learn.report import report

    paths = report(args.run_dirs, args.out, args.by)
    print(json.dumps({k: str(v) for k, v in paths.items()}))
    return 0


def _ablate(args: argparse.Namespace) -> int:
    """``manyhands ablate``: train DAPG under each value of one factor and seed, then report by condition."""
    from manyhands.learn.report import report
    from manyhands.learn.runner import train

    values = args.values or ABLATION_DEFAULTS[args.factor]
    runs = []
    for value in values:
        label = f"{args.factor}={value:g}"
        for seed in args.seeds:
            config = _config_from_args(args, seed)
            kwargs = dict(config.env.kwargs)
            num_demos = config.num_demos
            if args.factor == "friction":
                kwargs["object_friction_scale"] = value
            elif args.factor == "density":
                kwargs["object_density_scale"] = value
            elif args.factor == "pd":
                kwargs["finger_kp_scale"] = kwargs["finger_kd_scale"] = value
            else:
                num_demos = int(value)
            run_dir = args.out / f"{args.factor}_{value:g}" / f"seed{seed}"
            config = replace(config, env=replace(config.env, kwargs=kwargs), num_demos=num_demos,
                             out=run_dir, label=label)
            train(config, resume=(run_dir / "config.json").exists(), progress=not args.quiet)
            runs.append(run_dir)
    paths = report(runs, args.out / "report", by="label", title=f"DAPG ablation: {args.factor}")
    print(json.dumps({k: str(v) for k, v in paths.items()}))
    return 0
