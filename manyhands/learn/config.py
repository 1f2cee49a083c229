"""The configuration of one training run (:class:`TrainConfig`) and its ``config.json``.

:class:`TrainConfig` is the single source of defaults (the CLI's flags default to
None and take them from here) and checks every field's type and range when built,
so a ``config.json`` edited by hand -- or brought from elsewhere -- is refused with
one line naming the file and the field. Its env id must be a registered Gymnasium id
(:func:`manyhands.sim.registration.resolve_env_id`): a ``module:Env`` id would make
``gymnasium.make`` import that module, i.e. run code named by the run folder.
"""

from __future__ import annotations

import json
import numbers
import os
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from manyhands.errors import UserError
from manyhands.learn.bc import BCArgs
from manyhands.learn.dapg import DAPGArgs
from manyhands.learn.envs import EnvSpec
from manyhands.learn.npg import NPGArgs
from manyhands.learn.trpo import TRPOArgs

ALGOS = ("dapg", "trpo", "npg", "bc")
ARGS_CLASS = {"dapg": DAPGArgs, "trpo": TRPOArgs, "npg": NPGArgs, "bc": NPGArgs}
BACKENDS = ("local", "ray")
DEFAULT_ALGO = "dapg"
DEFAULT_ENV_ID = "manyhands/Relocate-v0"
# Fields that ``--resume`` may change: they do not alter the numbers computed (rollouts
# depend only on (seed, iteration), whatever the workers or backend), or, for
# ``iterations``, only how long the run goes on. Every other field must match.
RESUMABLE = ("iterations", "workers", "backend", "address", "checkpoint_every")
_DERIVED = ("task", "hand", "run_name")  # written by to_dict for readers, recomputed on load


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


def args_from_dict(cls: type, data: Any, name: str) -> Any:
    """A dataclass of plain numbers (BCArgs, NPGArgs...) from a dict, each field's type checked."""
    if not isinstance(data, dict):
        raise UserError(f"{name} must be an object of {cls.__name__} fields, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise UserError(f"{name}: {', '.join(map(repr, unknown))} not a field of {cls.__name__}")
    for key, value in data.items():
        kind = known[key].type  # a string under ``from __future__ import annotations``
        ok = (isinstance(value, bool) if kind == "bool" else
              isinstance(value, numbers.Integral) and not isinstance(value, bool) if kind == "int" else
              isinstance(value, numbers.Real) and not isinstance(value, bool) if kind == "float" else True)
        if not ok:
            raise UserError(f"{name}.{key} must be {'a number' if kind == 'float' else f'an {kind}'}, got {value!r}")
    try:
        return cls(**data)
    except UserError as exc:
        raise UserError(f"{name}: {exc}") from None


def default(name: str) -> Any:
    """The default of a :class:`TrainConfig` field (the CLI's defaults come from here)."""
    f = next(f for f in fields(TrainConfig) if f.name == name)
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    raise KeyError(f"{name} has no default")


@dataclass
class TrainConfig:
    """One training run."""

    algo: str
    """dapg | trpo | npg | bc"""
    env: EnvSpec
    """the environment"""
    out: Path
    """run directory"""
    demos: str | None = None
    """demonstrations (Minari id, .npz or .h5); required by dapg and bc"""
    num_demos: int | None = None
    """use only the first N demo episodes (None: all)"""
    seed: int = 0
    """seed of the network initialisation, rollouts and value fit"""
    iterations: int = 100
    """policy updates"""
    trajectories_per_iter: int = 200
    """episodes sampled per update (mjrl: 200)"""
    workers: int | None = None
    """rollout workers (None: one per CPU core)"""
    backend: str = "local"
    """local (process pool) | ray"""
    address: str | None = None
    """Ray cluster address (ray backend only; None starts a local instance)"""
    checkpoint_every: int = 5
    """iterations between checkpoints"""
    bc: BCArgs = field(default_factory=BCArgs)
    """behaviour-cloning warm start (dapg, bc)"""
    algo_args: NPGArgs = field(default_factory=NPGArgs)
    """NPGArgs / TRPOArgs / DAPGArgs of the algorithm"""
    hidden: tuple[int, ...] = (32, 32)
    """hidden sizes of the policy and the value MLPs"""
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
        """JSON-ready form."""
        return {
            "algo": self.algo, "env": self.env.to_dict(), "out": str(self.out), "demos": self.demos,
            "num_demos": self.num_demos, "seed": self.seed, "iterations": self.iterations,
            "trajectories_per_iter": self.trajectories_per_iter, "workers": self.workers,
            "backend": self.backend, "address": self.address, "checkpoint_every": self.checkpoint_every,
            "bc": asdict(self.bc), "algo_args": asdict(self.algo_args), "hidden": list(self.hidden),
            "label": self.label, "task": self.task, "hand": self.hand, "run_name": self.run_name,
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "config") -> TrainConfig:
        """Inverse of :meth:`to_dict`; UserError naming ``source`` and the field for anything invalid."""
        try:
            if not isinstance(data, dict):
                raise UserError(f"must be a JSON object, got {type(data).__name__}")
            known = {f.name for f in fields(cls)} | set(_DERIVED)
            unknown = sorted(set(data) - known)
            if unknown:
                raise UserError(f"unknown field(s) {', '.join(map(repr, unknown))}")
            missing = [k for k in ("algo", "env", "seed", "iterations", "trajectories_per_iter") if k not in data]
            if missing:
                raise UserError(f"missing field(s) {', '.join(missing)}")
            algo = data["algo"]
            if algo not in ALGOS:
                raise UserError(f"algo: unknown algorithm {algo!r} (choose from {', '.join(ALGOS)})")
            try:
                env = EnvSpec.from_dict(data["env"])
            except UserError as exc:
                raise UserError(f"env: {exc}") from None
            return cls(
                algo=algo, env=env, out=Path(_text("out", data.get("out", ".")) or "."), demos=data.get("demos"),
                num_demos=data.get("num_demos"), seed=data["seed"], iterations=data["iterations"],
                trajectories_per_iter=data["trajectories_per_iter"], workers=data.get("workers"),
                backend=data.get("backend", "local"), address=data.get("address"),
                checkpoint_every=data.get("checkpoint_every", default("checkpoint_every")),
                bc=args_from_dict(BCArgs, data.get("bc", {}), "bc"),
                algo_args=args_from_dict(ARGS_CLASS[algo], data.get("algo_args", {}), "algo_args"),
                hidden=data.get("hidden", default("hidden")), label=data.get("label", ""),
            )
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
