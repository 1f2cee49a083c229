"""Domain randomization for sim2real training, declared as one config: :class:`DomainRandomization`.

A config names a range for each randomized quantity; ``manyhands train ... --dr
real`` (a shipped config, ``manyhands/sim/dr/<name>.yaml``) or ``--dr PATH.yaml``
selects one. What the env already randomizes (object friction and density, finger
PD gains, object-pose noise, the fixed-pose observation) travels as env keyword
arguments (:meth:`DomainRandomization.to_env_kwargs`); the rest (object size,
joint damping and armature, action latency, control-rate jitter) is applied by
:class:`~manyhands.sim.wrappers.DomainRandomizationWrapper`. :func:`make` builds
an env with both; :func:`apply` wraps an env that was built with the kwargs.
Ranges and their sources: docs/sim2real/training.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from manyhands.config_files import load_yaml, parse_yaml
from manyhands.errors import UserError

Range = tuple[float, float]

MAX_LATENCY_STEPS = 2  # the bound: 0-2 control steps (40-80 ms at Relocate's 25 ms period)
MAX_JITTER = 0.3  # physics time per control step stays within +-30 % of the period (a stable 5 ms step)


def _meta(kind: str, bounds: Range, unit: str, doc: str) -> dict[str, Any]:
    """A field's metadata: range or single value, the bounds a config may ask for, its unit, what it scales."""
    return {"kind": kind, "bounds": bounds, "unit": unit, "doc": doc}


@dataclass(frozen=True)
class DomainRandomization:
    """Ranges of the quantities drawn per episode; the defaults randomize nothing.

    A ``(low, high)`` scale multiplies the model's nominal value by a value drawn
    uniformly from [low, high] at every reset; ``(1, 1)`` leaves it alone. In a
    YAML file a single number means ``(v, v)``. The ``bounds`` in each field's
    metadata are what a config may ask for (wider is refused as a likely typo).
    """

    object_friction_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.1, 10.0), "x nominal (0.8 sliding)", "object friction coefficients (sliding, torsional, rolling)"))
    object_density_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.1, 10.0), "x nominal (YCB mass)", "object mass and inertia"))
    object_size_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.5, 2.0), "x nominal", "object size, uniform about its centre; mass follows at fixed density"))
    finger_kp_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.1, 10.0), "x nominal", "finger PD stiffness (position actuator kp)"))
    finger_kd_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.1, 10.0), "x nominal", "finger PD damping (position actuator kd)"))
    joint_damping_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.1, 10.0), "x nominal", "passive damping of every robot joint (arm or root, and fingers)"))
    joint_armature_scale: Range = field(default=(1.0, 1.0), metadata=_meta(
        "range", (0.1, 10.0), "x nominal", "armature (reflected rotor inertia) of every robot joint"))
    object_pos_noise: float = field(default=0.0, metadata=_meta(
        "value", (0.0, 0.1), "m (std)", "additive Gaussian noise on the observed object position"))
    object_rot_noise: float = field(default=0.0, metadata=_meta(
        "value", (0.0, 0.5), "rad (std)", "observed object orientation turned by a Gaussian rotation vector"))
    action_latency_steps: tuple[int, int] = field(default=(0, 0), metadata=_meta(
        "range", (0, MAX_LATENCY_STEPS), "control steps", "delay of every action, an integer drawn per episode"))
    control_jitter: float = field(default=0.0, metadata=_meta(
        "value", (0.0, MAX_JITTER), "fraction of the control period",
        "physics time of each control step drawn from period x U(1 - j, 1 + j)"))
    fixed_object_pose: bool = field(default=False, metadata={
        "kind": "flag", "doc": "observe the (noisy) object pose of the episode start all episode, as the real "
                               "robot's one ICP estimate"})

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _check(f, getattr(self, f.name)))

    def to_env_kwargs(self) -> dict[str, Any]:
        """The env keyword arguments of the quantities ``ManyHandsEnv`` randomizes itself."""
        def scale(r: Range) -> float | Range:
            return r[0] if r[0] == r[1] else r
        return {
            "object_friction_scale": scale(self.object_friction_scale),
            "object_density_scale": scale(self.object_density_scale),
            "finger_kp_scale": scale(self.finger_kp_scale),
            "finger_kd_scale": scale(self.finger_kd_scale),
            "object_pos_noise": self.object_pos_noise,
            "object_rot_noise": self.object_rot_noise,
            "fixed_object_pose": self.fixed_object_pose,
        }

    @property
    def needs_wrapper(self) -> bool:
        """Whether anything beyond the env kwargs is randomized (size, damping, armature, latency, jitter)."""
        return (self.object_size_scale != (1.0, 1.0) or self.joint_damping_scale != (1.0, 1.0)
                or self.joint_armature_scale != (1.0, 1.0) or self.action_latency_steps != (0, 0)
                or self.control_jitter > 0)

    def to_dict(self) -> dict[str, Any]:
        """Plain YAML-ready values (lists for ranges), the inverse of :func:`from_dict`."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _check(f: dataclasses.Field, value: Any) -> Any:
    """The validated value of one field (a number becomes a (v, v) range); one-line UserError otherwise."""
    kind = f.metadata["kind"]
    if kind == "flag":
        if not isinstance(value, bool):
            raise UserError(f"domain randomization {f.name}: expected true or false, got {value!r}")
        return value
    lo, hi = f.metadata["bounds"]
    integer = f.name == "action_latency_steps"
    unit = f.metadata["unit"]

    def number(v: Any) -> float:
        ok = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok or not math.isfinite(v):
            what = "an integer" if integer else "a number"
            raise UserError(f"domain randomization {f.name}: expected {what}, got {v!r}")
        if not lo <= v <= hi or (kind == "range" and not integer and v <= 0):
            raise UserError(f"domain randomization {f.name}: {v!r} is outside [{lo}, {hi}] ({unit})"
                            + ("; a scale must be positive" if not integer and v <= 0 and kind == "range" else ""))
        return int(v) if integer else float(v)

    if kind == "value":
        return number(value)
    if isinstance(value, (list, tuple)):
        if len(value) != 2:
            raise UserError(f"domain randomization {f.name}: a range is [low, high], got {list(value)!r}")
        low, high = number(value[0]), number(value[1])
        if low > high:
            raise UserError(f"domain randomization {f.name}: low {low} is above high {high}")
        return (low, high)
    v = number(value)
    return (v, v)


def from_dict(data: Any, what: str = "domain randomization") -> DomainRandomization:
    """A config from a mapping (a YAML file's contents); unknown keys are refused, naming the known ones."""
    if not isinstance(data, dict):
        raise UserError(f"{what}: expected a mapping of field: value, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(DomainRandomization)]
    unknown = sorted(set(map(str, data)) - set(names))
    if unknown:
        raise UserError(f"{what}: unknown key(s) {', '.join(unknown)}; known: {', '.join(names)}")
    try:
        return DomainRandomization(**data)
    except UserError as exc:
        raise UserError(f"{what}: {exc}") from None


def shipped_configs() -> list[str]:
    """Names of the configs shipped with manyhands (``manyhands/sim/dr/<name>.yaml``)."""
    folder = resources.files("manyhands.sim") / "dr"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_dr(name_or_path: str | Path) -> DomainRandomization:
    """A config by shipped name (``real``) or from a YAML file path."""
    text = str(name_or_path)
    if text in shipped_configs():
        source = resources.files("manyhands.sim") / "dr" / f"{text}.yaml"
        return from_dict(parse_yaml(source.read_text(encoding="utf-8"), f"dr config {text!r}"), f"dr config {text!r}")
    path = Path(text)
    if path.suffix.lower() not in (".yaml", ".yml") and not path.exists():
        raise UserError(f"--dr {text!r}: not a shipped config ({', '.join(shipped_configs())}) nor a .yaml file")
    label = f"dr config {text!r}"
    return from_dict(load_yaml(path, "dr config"), label)


def save_dr(dr: DomainRandomization, path: str | Path) -> None:
    """Write ``dr`` as YAML that :func:`load_dr` reads back to an equal config."""
    import yaml

    Path(path).write_text(yaml.safe_dump(dr.to_dict(), sort_keys=False), encoding="utf-8")


def apply(env: Any, dr: DomainRandomization, seed: int | None = None) -> Any:
    """Wrap an env built with ``dr.to_env_kwargs()`` in the wrapper that applies the rest of ``dr``."""
    from manyhands.sim.wrappers import DomainRandomizationWrapper

    return DomainRandomizationWrapper(env, dr, seed)


def make(env_id: str, dr: DomainRandomization, seed: int | None = None, **kwargs: Any) -> Any:
    """``make_env(env_id, **kwargs)`` with ``dr``'s env kwargs, wrapped by :func:`apply`.

    A keyword argument that ``dr`` also sets must agree with it (else a UserError):
    a run's randomization has one source.
    """
    from manyhands.sim.registration import make_env

    dr_kwargs = dr.to_env_kwargs()
    def same(a: Any, b: Any) -> bool:
        return (tuple(a) if isinstance(a, list) else a) == (tuple(b) if isinstance(b, list) else b)
    clash = sorted(k for k in set(kwargs) & set(dr_kwargs) if not same(kwargs[k], dr_kwargs[k]))
    if clash:
        raise UserError(f"env kwargs {', '.join(clash)} contradict the domain randomization config; set them in one place")
    return apply(make_env(env_id, **{**kwargs, **dr_kwargs}), dr, seed)
