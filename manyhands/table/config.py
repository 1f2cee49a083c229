"""The configuration of a Table II grid (:class:`GridConfig`): the single source of its defaults.

The defaults are the paper's budget where the paper states it (docs/learning/README.md
names the source of each): 200 trajectories per iteration, 50 demonstrations per
task, three seeds, the five tasks and three hands of Table II, DAPG against TRPO.
The paper gives no iteration count; 100 is this project's (the issue-6 floor run's).
:data:`QUICK` makes the smallest grid that still runs every stage (``--quick``).

Fields split in three: those that change what is computed (the grid's identity: an
``--out`` folder holds one grid, a different one is refused); :data:`SELECTION`, which
cells a run works on (a re-run with more tasks, hands, algorithms or seeds grows the
grid, and the table keeps every cell computed so far); and :data:`SETTABLE` ones,
which a re-run may change (where rollouts run, how often runs checkpoint, the demo
gate of DAPG runs not yet started).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, fields, replace
from typing import Any

from manyhands.errors import UserError

# Grid task name -> (``manyhands operator --task``, ``--object``).
TASKS: dict[str, tuple[str, str | None]] = {
    "relocate-tomato_soup_can": ("relocate", "tomato_soup_can"),
    "relocate-potted_meat_can": ("relocate", "potted_meat_can"),
    "relocate-mustard_bottle": ("relocate", "mustard_bottle"),
    "flip": ("flip", None),
    "door": ("door", None),
}
GRID_ALGOS = ("dapg", "trpo")  # Table II's two columns: DAPG and its RL baseline
BACKENDS = ("local", "ray")
SETTABLE = ("workers", "backend", "address", "checkpoint_every", "min_demos")
# Which cells an invocation runs: a cell's result does not depend on which others share its folder.
SELECTION = ("tasks", "hands", "algos", "seeds")


@dataclass(frozen=True)
class GridConfig:
    """One Table II grid: which cells, and the budget of each stage."""

    tasks: tuple[str, ...] = tuple(TASKS)
    """Table II's rows"""
    hands: tuple[str, ...] = ("svh", "adroit", "allegro")
    """robot hands (the paper's Schunk, Adroit, Allegro)"""
    algos: tuple[str, ...] = GRID_ALGOS
    """dapg and/or trpo"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds of every cell (the paper uses three)"""
    demo_episodes: int = 50
    """scripted-operator episodes recorded per task (the paper collects 50 demonstrations)"""
    demo_seed: int = 0
    """the scripted operator's seed (its hand shape and first scene)"""
    min_demos: int = 10
    """replay-checked demos a DAPG run needs; fewer fails the run with the count"""
    iterations: int = 100
    """policy updates per run"""
    trajectories_per_iter: int = 200
    """episodes sampled per update (the paper's 200)"""
    eval_episodes: int = 100
    """evaluation episodes per run"""
    workers: int | None = None
    """rollout and translation processes (none: each command's default)"""
    backend: str = "local"
    """where training rollouts run: local or ray"""
    address: str | None = None
    """Ray cluster address (ray backend only)"""
    checkpoint_every: int = 5
    """iterations between a run's checkpoints"""

    def __post_init__(self) -> None:
        from manyhands.robots.registry import list_hands

        _names("task", self.tasks, tuple(TASKS))
        _names("hand", self.hands, tuple(h for h in list_hands() if h != "customized"))
        _names("algo", self.algos, GRID_ALGOS)
        if not self.seeds:
            raise UserError("--seeds: give at least one seed")
        for seed in self.seeds:
            _integer("--seeds", seed, 0)
        if len(set(self.seeds)) != len(self.seeds):
            raise UserError(f"--seeds repeats a seed: {' '.join(map(str, self.seeds))}")
        _integer("--demo-seed", self.demo_seed, 0)
        for name in ("demo_episodes", "min_demos", "iterations", "trajectories_per_iter", "eval_episodes",
                     "checkpoint_every"):
            _integer(_flag(name), getattr(self, name), 1)
        if self.workers is not None:
            _integer("--workers", self.workers, 1)
        if self.backend not in BACKENDS:
            raise UserError(f"--backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.address is not None and self.backend != "ray":
            raise UserError("--address needs --backend ray")

    @property
    def cells(self) -> list[tuple[str, str]]:
        """Every (task, hand), in row order."""
        return [(task, hand) for task in self.tasks for hand in self.hands]

    def identity(self) -> dict[str, Any]:
        """The fields that change what each cell computes (all but :data:`SETTABLE` and :data:`SELECTION`)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in SETTABLE + SELECTION}

    def grown_by(self, given: GridConfig) -> GridConfig:
        """This grid with ``given``'s cells added (known ones keep their order) and its settable fields."""
        union = {name: _union(getattr(self, name), getattr(given, name)) for name in SELECTION}
        union["seeds"] = tuple(sorted(union["seeds"]))
        return replace(given, **union)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (tuples as lists)."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Any, source: str) -> GridConfig:
        """Inverse of :meth:`to_dict`; UserError naming ``source`` for anything that is not a grid config."""
        if not isinstance(data, dict):
            raise UserError(f"{source}: config must be an object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise UserError(f"{source}: unknown config field(s) {', '.join(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        try:
            return cls(**values)
        except (UserError, TypeError) as exc:
            raise UserError(f"{source}: {exc}") from None


def _flag(name: str) -> str:
    """The command-line flag of a field."""
    return "--" + name.replace("_", "-")


def _integer(name: str, value: Any, minimum: int) -> None:
    """Refuse anything but an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise UserError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _union(saved: tuple[Any, ...], given: tuple[Any, ...]) -> tuple[Any, ...]:
    """``saved``, then what ``given`` adds, in its order."""
    return saved + tuple(v for v in given if v not in saved)


def _names(kind: str, values: tuple[str, ...], known: tuple[str, ...]) -> None:
    """Refuse an empty, repeating or unknown list of names, naming the known ones."""
    if not values:
        raise UserError(f"--{kind}s: give at least one {kind}")
    unknown = [v for v in values if v not in known]
    if unknown:
        raise UserError(f"unknown {kind}(s) {', '.join(map(repr, unknown))}: choose from {', '.join(known)}")
    if len(set(values)) != len(values):
        raise UserError(f"--{kind}s repeats a {kind}: {','.join(values)}")


# ``--quick``: the fields it changes. Every stage runs, in under a minute per cell on two cores.
QUICK: dict[str, Any] = {"seeds": (0,), "demo_episodes": 3, "min_demos": 1, "iterations": 2,
                         "trajectories_per_iter": 4, "eval_episodes": 2, "checkpoint_every": 1}


def default_of(name: str) -> Any:
    """A field's default (read from the class: no config is built, so no hand registry is loaded)."""
    return next(f.default for f in fields(GridConfig) if f.name == name)


def config_differences(saved: GridConfig, given: GridConfig) -> list[str]:
    """``--flag given (the grid has saved)`` for each identity field that differs."""
    ours, theirs = given.identity(), saved.identity()
    return [f"{_flag(k)} {_shown(ours[k])} (the grid has {_shown(theirs[k])})" for k in ours if ours[k] != theirs[k]]


def _shown(value: Any) -> str:
    """A value as typed on the command line."""
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
