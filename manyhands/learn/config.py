"""The configuration of one training run (:class:`TrainConfig`) and its ``config.json``.

:class:`TrainConfig` is the single source of defaults: the CLI's flags are made from
its fields (and those of the algorithm dataclasses) by :mod:`manyhands.learn.options`,
default to None and take their values from here. Every field's type and range is
checked when the config is built, so a ``config.json`` edited by hand -- or brought
from elsewhere -- is refused with one line naming the file and the field. Its env id
must be a registered Gymnasium id (:func:`manyhands.sim.registration.resolve_env_id`):
a ``module:Env`` id would make ``gymnasium.make`` import that module, i.e. run code
named by the run folder.

``config.json`` is :func:`~manyhands.learn.options.to_plain` of the config (``asdict``)
plus ``format`` and, for readers, ``task``, ``hand`` and ``run_name``. Files of format
1 (no ``format`` key, written before the fields of format 2 existed) still load: a
field they lack takes its default, which is what those runs used -- except
``envs_per_worker``, whose default became 10 with format 3: older files get 1. ``PRESETS`` are named sets
of field values (``train --preset``); a config.json holds the resolved fields, never a preset name.
"""

from __future__ import annotations

import json
import numbers
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from manyhands.errors import UserError
from manyhands.learn.bc import BCArgs
from manyhands.learn.dapg import DAPGArgs
from manyhands.learn.envs import EnvSpec
from manyhands.learn.npg import NPGArgs
from manyhands.learn.options import from_plain, to_plain
from manyhands.learn.policies import INIT_LOG_STD
from manyhands.learn.trpo import TRPOArgs

Algo = Literal["dapg", "trpo", "npg", "bc"]
Backend = Literal["local", "ray"]
ALGOS: tuple[str, ...] = typing.get_args(Algo)
BACKENDS: tuple[str, ...] = typing.get_args(Backend)
# The hyper-parameters of each algorithm; bc uses only the value fit's (gamma, vf_*) of NPGArgs.
ARGS_CLASS = {"dapg": DAPGArgs, "trpo": TRPOArgs, "npg": NPGArgs, "bc": NPGArgs}
DEFAULT_ALGO = "dapg"
DEFAULT_ENV_ID = "manyhands/Relocate-v0"
# Fields that ``--resume`` may change: they do not alter the numbers computed (rollouts
# depend only on (seed, iteration), whatever the workers or backend), or, for
# ``iterations``, only how long the run goes on. Every other field must match.
RESUMABLE = ("iterations", "workers", "backend", "address", "checkpoint_every")
CONFIG_FORMAT = 4  # 2: "format" written, init_log_std, bc.log_std and algo_args.demo_weight added; 3: envs_per_worker;
# 4: value_hidden, bc.transforms, algo_args.vf_weight_decay, vf_features and surrogate (defaults: what older runs did)
# Fields added after format 1 whose default then differs from what older runs did (format, value they ran with).
_OLD_DEFAULTS = {"envs_per_worker": (3, 1)}
_DERIVED = ("task", "hand", "run_name")  # written by to_dict for readers, recomputed on load
# Present in every config.json ever written; refused when absent rather than defaulted.
_REQUIRED = ("algo", "env", "seed", "iterations", "trajectories_per_iter")

# Named sets of field values (``train --preset``), applied before the flags given, which override them.
# Keys: a TrainConfig field, or ``bc.<field>`` / ``algo_args.<field>`` (algo_args fields apply where the
# algorithm has them). mjrl: aravindr93/mjrl's DAPG as run by hand_dapg's dapg/examples/dapg.txt
# (docs/learning/README.md#--preset-mjrl).
PRESETS: dict[str, dict[str, Any]] = {
    "mjrl": {
        "hidden": (32, 32), "init_log_std": 0.0, "value_hidden": (128, 128),
        "trajectories_per_iter": 200, "iterations": 100,
        "bc.epochs": 5, "bc.batch_size": 32, "bc.lr": 1e-3, "bc.log_std": "demos", "bc.transforms": True,
        "algo_args.gamma": 0.995, "algo_args.gae_lambda": 0.97, "algo_args.step_size": 0.05,
        "algo_args.cg_iters": 10, "algo_args.cg_damping": 1e-4, "algo_args.fisher_subsample": 1,
        "algo_args.vf_epochs": 2, "algo_args.vf_batch_size": 64, "algo_args.vf_lr": 1e-3,
        "algo_args.vf_weight_decay": 1e-3, "algo_args.vf_features": "mjrl",
        "algo_args.lambda0": 1e-2, "algo_args.lambda1": 0.95, "algo_args.demo_weight": "mjrl",
        "algo_args.surrogate": "mjrl",
    },
}


def _integer(name: str, value: Any, minimum: int, optional: bool = False) -> int | None:
    """``value`` as an int >= ``minimum`` (None allowed when ``optional``); UserError naming ``name``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise UserError(f"{name} must be an integer >= {minimum}{' or null' if optional else ''}, got {value!r}")
    return int(value)


def _text(name: str, value: Any, optional: bool = False) -> str | None:
    """``value`` as a string (None allowed when ``optional``)."""
    if value is None and optional:
        return None
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str):
        raise UserError(f"{name} must be a string{' or null' if optional else ''}, got {value!r}")
    return value


@dataclass
class TrainConfig:
    """One training run."""

    algo: Algo
    """dapg | trpo | npg | bc"""
    env: EnvSpec
    """the environment"""
    out: Path
    """run directory"""
    demos: str | None = None
    """demonstrations: a Minari dataset id, an .npz or .h5 of observations and actions, or lerobot:DIR (dapg and bc need them)"""
    num_demos: int | None = None
    """use only the first N demo episodes (none: all)"""
    seed: int = 0
    """seed of the network initialisation, rollouts and value fit"""
    iterations: int = 100
    """policy updates in all; with --resume a new total, to continue longer"""
    trajectories_per_iter: int = 200
    """episodes sampled per update (mjrl's number)"""
    workers: int | None = None
    """rollout processes (none: one per CPU core)"""
    envs_per_worker: int = 10
    """envs each rollout process steps in lockstep, with one policy evaluation per step for all \
(episodes run in fixed groups of this size, so the numbers do not depend on --workers)"""
    backend: Backend = "local"
    """where rollouts run: local (a process pool) or ray"""
    address: str | None = None
    """Ray cluster address (ray backend only; none starts a local instance)"""
    checkpoint_every: int = 5
    """iterations between checkpoints"""
    bc: BCArgs = field(default_factory=BCArgs)
    """behaviour-cloning warm start (dapg, bc)"""
    algo_args: NPGArgs = field(default_factory=NPGArgs)
    """NPGArgs / TRPOArgs / DAPGArgs of the algorithm"""
    hidden: tuple[int, ...] = (32, 32)
    """hidden layer widths of the policy MLP, and of the value MLP unless --value-hidden is given (mjrl's policy sizes)"""
    value_hidden: tuple[int, ...] | None = None
    """hidden layer widths of the value MLP (none: those of --hidden; mjrl's baseline: 128 128)"""
    init_log_std: float = INIT_LOG_STD
    """log std of the policy's exploration noise at the start (the paper's -0.5, std ~0.6)"""
    label: str = ""
    """free-form condition name for reports (ablations set it)"""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise UserError(f"unknown algorithm {self.algo!r}: choose from {', '.join(ALGOS)}")
        if not isinstance(self.env, EnvSpec):
            raise UserError(f"env must be an EnvSpec, got {type(self.env).__name__}")
        self.out = Path(self.out)
        self.demos = _text("demos", self.demos, optional=True) or None
        if self.algo in ("dapg", "bc") and not self.demos:
            raise UserError(f"{self.algo} needs demonstrations (--demos)")
        self.num_demos = _integer("num_demos", self.num_demos, 1, optional=True)
        self.seed = _integer("seed", self.seed, 0)
        self.iterations = _integer("iterations", self.iterations, 0)
        self.trajectories_per_iter = _integer("trajectories_per_iter", self.trajectories_per_iter, 1)
        self.workers = _integer("workers", self.workers, 1, optional=True)
        self.envs_per_worker = _integer("envs_per_worker", self.envs_per_worker, 1)
        if self.backend not in BACKENDS:
            raise UserError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        self.address = _text("address", self.address, optional=True)
        self.checkpoint_every = _integer("checkpoint_every", self.checkpoint_every, 1)
        if not isinstance(self.bc, BCArgs):
            raise UserError(f"bc must be a BCArgs, got {type(self.bc).__name__}")
        if not isinstance(self.algo_args, ARGS_CLASS[self.algo]):
            raise UserError(
                f"{self.algo} takes {ARGS_CLASS[self.algo].__name__}, got {type(self.algo_args).__name__}")
        if isinstance(self.hidden, (str, bytes)) or not hasattr(self.hidden, "__iter__"):
            raise UserError(f"hidden must be a list of layer widths, got {self.hidden!r}")
        self.hidden = tuple(_integer("hidden (each width)", w, 1) for w in self.hidden)
        if self.value_hidden is not None:
            if isinstance(self.value_hidden, (str, bytes)) or not hasattr(self.value_hidden, "__iter__"):
                raise UserError(f"value_hidden must be a list of layer widths or null, got {self.value_hidden!r}")
            self.value_hidden = tuple(_integer("value_hidden (each width)", w, 1) for w in self.value_hidden)
        if (isinstance(self.init_log_std, bool) or not isinstance(self.init_log_std, numbers.Real)
                or not -20 <= self.init_log_std <= 5):
            raise UserError(f"init_log_std must be a number in [-20, 5], got {self.init_log_std!r}")
        self.label = _text("label", self.label)

    @property
    def task(self) -> str:
        """Task name for reports: the env's name, plus the object when there is one."""
        name = self.env.env_id.split("/")[-1].rsplit("-v", 1)[0]
        obj = self.env.kwargs.get("object")
        return f"{name}-{obj}" if obj else name

    @property
    def hand(self) -> str:
        """Hand name for reports (``-`` for envs without one)."""
        return str(self.env.kwargs.get("hand", "-"))

    @property
    def run_name(self) -> str:
        """CleanRL-style run name: env, algorithm, seed."""
        return f"{self.task}__{self.hand}__{self.algo}__{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: ``asdict`` plus the format and the derived names."""
        return {"format": CONFIG_FORMAT, **to_plain(self), "task": self.task, "hand": self.hand,
                "run_name": self.run_name}

    @classmethod
    def from_dict(cls, data: Any, source: str = "config") -> TrainConfig:
        """Inverse of :meth:`to_dict`; UserError naming ``source`` and the field for anything invalid."""
        try:
            if not isinstance(data, dict):
                raise UserError(f"must be a JSON object, got {type(data).__name__}")
            version = data.get("format", 1)
            if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= CONFIG_FORMAT:
                raise UserError(f"format {version!r} is not one this manyhands reads (1 to {CONFIG_FORMAT}); "
                                "a newer version may have written it")
            body = {k: v for k, v in data.items() if k not in _DERIVED and k != "format"}
            missing = [k for k in _REQUIRED if k not in body]
            if missing:
                raise UserError(f"missing field(s) {', '.join(missing)}")
            algo = body["algo"]
            if algo not in ALGOS:
                raise UserError(f"algo: unknown algorithm {algo!r} (choose from {', '.join(ALGOS)})")
            body.setdefault("out", ".")
            for name, (since, old) in _OLD_DEFAULTS.items():
                if version < since:
                    body.setdefault(name, old)
            return from_plain(cls, body, overrides={"algo_args": ARGS_CLASS[algo]})
        except UserError as exc:
            raise UserError(f"{source}: {exc}") from None


def load_config(run_dir: str | Path) -> TrainConfig:
    """The checked config of a run directory (UserError when it is not a run or its config.json is invalid)."""
    run_dir = Path(run_dir)
    path = run_dir / "config.json"
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such folder")
    if not path.is_file():
        raise UserError(f"{run_dir}: not a training run (no config.json)")
    try:
        data = json.loads(path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    config = TrainConfig.from_dict(data, source=str(path))
    config.out = run_dir
    return config
