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


# What --resume may change (the rest must match the run's config.json); see manyhands.learn.config.RESUMABLE.
RESUME_HELP = ("continue the run in --out from its newest good checkpoint. Flags not given are taken from its "
               "config.json; a given flag that differs from it is refused, except --iterations (a new total, "
               "to continue longer), --workers, --backend, --address and --checkpoint-every, which do not "
               "change the numbers computed")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train``, ``eval``, ``report`` and ``ablate`` commands."""
    p = subparsers.add_parser("train", help="train a policy (dapg, trpo, npg or bc) on a Gymnasium env")
    _add_train_args(p)
    p.add_argument("--resume", action="store_true", help=RESUME_HELP)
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
    """Arguments shared by train and ablate; defaults None (filled from TrainConfig), so that given flags show.

    All but the env's are made from the fields of TrainConfig, BCArgs and the algorithms' dataclasses
    (:func:`manyhands.learn.options.add_options`): a new field is a new flag, its docstring the help.
    """
    from manyhands.learn.bc import BCArgs
    from manyhands.learn.config import ALGOS, DEFAULT_ALGO, DEFAULT_ENV_ID, PRESETS, TrainConfig
    from manyhands.learn.options import add_options

    p.add_argument("--algo", choices=ALGOS, help=f"(default {DEFAULT_ALGO})")
    p.add_argument("--env", help=f"a registered Gymnasium id (default {DEFAULT_ENV_ID})")
    p.add_argument("--object", default="tomato_soup_can" if ablation else None,
                   help="object of the task (manyhands Relocate)")
    # The paper's ablations use the Schunk SVH hand.
    p.add_argument("--hand", default="svh" if ablation else None, help="robot hand (manyhands envs)")
    p.add_argument("--env-kwargs", help="more gymnasium.make keyword arguments, as a JSON object")
    p.add_argument("--max-episode-steps", type=int, help="override the env's horizon")
    p.add_argument("--dr", help="domain randomization: a shipped config (real) or a YAML file "
                                "(docs/sim2real/training.md)")
    p.add_argument("--no-adroit-reward-fix", action="store_true", default=None,
                   help="keep gymnasium-robotics' Adroit v1 reward sign bug (see manyhands.learn.envs)")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="a named set of settings, applied before the flags given (which override it): mjrl, "
                        "aravindr93/mjrl's DAPG as the DAPG paper's code ran it (docs/learning/README.md#--preset-mjrl)")
    add_options(p, TrainConfig, exclude=_not_flags(ablation))
    add_options(p.add_argument_group("behaviour cloning (the warm start of dapg and bc)"), BCArgs, prefix="bc")
    group = p.add_argument_group("the algorithm (bc uses only --gamma and the --vf-* value fit)")
    for cls, used_by in _algo_classes():
        add_options(group, cls, exclude=used_by.keys() - {n for n, a in used_by.items() if a[0] is cls},
                    note={n: f"({', '.join(a[1])} only)" for n, a in used_by.items() if len(a[1]) == 1})
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


_MISSING = object()


def _not_flags(ablation: bool = False) -> tuple[str, ...]:
    """TrainConfig fields without a flag of their own (ablate sets seed and label per condition)."""
    return ("algo", "env", "out", *(("seed", "label") if ablation else ()))


def _algo_classes() -> list[tuple[type, dict[str, tuple[type, tuple[str, ...]]]]]:
    """Each algorithm dataclass, with every algorithm field -> (the first class that has it, the algos using it)."""
    from dataclasses import fields as dc_fields

    from manyhands.learn.config import ARGS_CLASS

    classes = list(dict.fromkeys(ARGS_CLASS.values()))
    used_by: dict[str, tuple[type, tuple[str, ...]]] = {}
    for cls in classes:
        for f in dc_fields(cls):
            if f.name not in used_by:
                algos = tuple(a for a in ARGS_CLASS if a != "bc" and f.name in {g.name for g in dc_fields(ARGS_CLASS[a])})
                used_by[f.name] = (cls, algos)
    return [(cls, used_by) for cls in classes]


def _env_kwargs(text: str | None) -> dict:
    """The --env-kwargs JSON object."""
    from manyhands.errors import UserError

    if text is None:
        return {}
    try:
        kwargs = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"--env-kwargs is not valid JSON ({exc})") from None
    if not isinstance(kwargs, dict):
        raise UserError(f"--env-kwargs must be a JSON object, got {text!r}")
    return kwargs


def _algo_flags(args: argparse.Namespace) -> dict:
    """The algorithm fields given on the command line (of any algorithm), by field name."""
    from manyhands.learn.options import given_fields

    given: dict = {}
    for cls, _ in _algo_classes():
        given.update(given_fields(args, cls))
    return given


def _apply_preset(args: argparse.Namespace, algo: str) -> None:
    """Fill the flags not given with ``--preset``'s values (algorithm settings only where ``algo`` has them)."""
    from manyhands.learn.config import ARGS_CLASS, PRESETS
    from manyhands.learn.options import dest

    if getattr(args, "preset", None) is None:
        return
    algo_fields = {f.name for f in fields(ARGS_CLASS[algo])}
    for key, value in PRESETS[args.preset].items():
        group, _, name = key.rpartition(".")
        if group == "algo_args" and name not in algo_fields:
            continue
        target = dest("bc" if group == "bc" else "", name)
        if getattr(args, target, None) is None:
            setattr(args, target, list(value) if isinstance(value, tuple) else value)


def _config_from_args(args: argparse.Namespace, seed: int | None):
    """A TrainConfig from the parsed arguments; flags not given take the dataclasses' defaults."""
    from manyhands.errors import UserError
    from manyhands.learn.bc import BCArgs
    from manyhands.learn.config import ARGS_CLASS, DEFAULT_ALGO, DEFAULT_ENV_ID, TrainConfig
    from manyhands.learn.envs import EnvSpec
    from manyhands.learn.options import flag, given_fields

    kwargs = _env_kwargs(args.env_kwargs)
    if args.object:
        kwargs["object"] = args.object
    if args.hand:
        kwargs["hand"] = args.hand
    spec = EnvSpec(args.env or DEFAULT_ENV_ID, kwargs, args.max_episode_steps, not args.no_adroit_reward_fix,
                   _dr_fields(args))
    algo = args.algo or DEFAULT_ALGO
    _apply_preset(args, algo)
    args_class = ARGS_CLASS[algo]
    algo_given = _algo_flags(args)
    foreign = [name for name in algo_given if name not in {f.name for f in fields(args_class)}]
    if foreign:
        raise UserError(f"{', '.join(flag('', n) for n in foreign)}: not a setting of --algo {algo}")
    values = given_fields(args, TrainConfig, names=[f.name for f in fields(TrainConfig)
                                                    if f.name not in _not_flags()])
    if seed is not None:
        values["seed"] = seed
    return TrainConfig(algo=algo, env=spec, out=args.out, bc=BCArgs(**given_fields(args, BCArgs, prefix="bc")),
                       algo_args=args_class(**algo_given), **values)


def _dr_fields(args: argparse.Namespace) -> dict | None:
    """The fields of the --dr config (None without --dr)."""
    if getattr(args, "dr", None) is None:
        return None
    from manyhands.sim.randomization import load_dr

    return load_dr(args.dr).to_dict()


def _flag_values(config) -> dict:
    """What each train flag stands for in a TrainConfig (None where the config has no such value), by dest."""
    from manyhands.learn.options import option_values

    env = config.env
    values = {"algo": config.algo, "env": env.env_id, "object": env.kwargs.get("object"),
              "hand": env.kwargs.get("hand"), "max_episode_steps": env.max_episode_steps,
              "no_adroit_reward_fix": not env.fix_adroit_reward, "dr": env.domain_randomization}
    values.update({k: v for k, v in option_values(config).items() if k not in (*_not_flags(), "bc", "algo_args")})
    values.update(option_values(config.bc, prefix="bc"))
    values.update({name: getattr(config.algo_args, name, None) for name in _algo_classes()[0][1]})
    return values


def _resume_config(args: argparse.Namespace):
    """The run's config for ``train --resume``: given flags must agree with it, except the resumable ones."""
    from manyhands.errors import UserError
    from manyhands.learn.config import RESUMABLE, load_config

    config = load_config(args.out)
    _apply_preset(args, args.algo or config.algo)
    saved = _flag_values(config)
    conflicts = []
    for flag, value in saved.items():
        given = getattr(args, flag, None)
        if given is None or flag in RESUMABLE:
            continue
        given = tuple(given) if isinstance(given, list) else given  # nargs="+" (--hidden)
        if flag == "dr":  # a name or a file: compare what it holds
            given = _dr_fields(args)
        same = given == value or (flag == "demos" and value is not None
                                  and Path(given).resolve() == Path(value).resolve())
        if not same:
            conflicts.append(f"--{flag.replace('_', '-')} {given} (the run has {value})")
    for key, value in _env_kwargs(args.env_kwargs).items():
        if config.env.kwargs.get(key, _MISSING) != value:
            conflicts.append(f"--env-kwargs {key}={value!r} (the run has {config.env.kwargs.get(key, 'none')!r})")
    if conflicts:
        raise UserError(f"{args.out}: --resume refuses flags that differ from its config.json: "
                        f"{'; '.join(conflicts)}")
    changes = {f: getattr(args, f) for f in RESUMABLE if getattr(args, f) is not None}
    return replace(config, **changes)


def _train(args: argparse.Namespace) -> int:
    """Run or resume ``manyhands train``."""
    from manyhands.learn.runner import train

    config = _resume_config(args) if args.resume else _config_from_args(args, args.seed)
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


def _ablation_values(factor: str, values: list[float] | None) -> tuple[float, ...]:
    """The factor's values, checked: scales finite and > 0, demo counts whole numbers >= 1."""
    import math

    from manyhands.errors import UserError

    values = tuple(values or ABLATION_DEFAULTS[factor])
    for value in values:
        if factor == "num_demos":
            if not (math.isfinite(value) and value >= 1 and value == int(value)):
                raise UserError(f"--values: num_demos takes whole numbers >= 1, got {value:g}")
        elif not (math.isfinite(value) and value > 0):
            raise UserError(f"--values: a {factor} scale must be a finite number > 0, got {value:g}")
    if len(set(values)) != len(values):
        raise UserError(f"--values repeats a value: {' '.join(f'{v:g}' for v in values)}")
    return values


def _ablate(args: argparse.Namespace) -> int:
    """``manyhands ablate``: train DAPG under each value of one factor and seed, then report by condition."""
    from manyhands.learn.report import report
    from manyhands.learn.runner import train

    values = _ablation_values(args.factor, args.values)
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
