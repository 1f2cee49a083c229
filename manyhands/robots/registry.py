"""Registry of robot hands: pick a hand by name, build it fresh each time.

Each name maps to a builder, given as an entry-point string (``"module:function"``,
as :mod:`manyhands.sim.registration` does for envs) or as a callable. A string is
imported only when that hand is first built, so listing hands -- and ``import
manyhands`` -- stays cheap, this module imports no hand module (no import cycle),
and one hand whose dependencies fail to import leaves every other name usable.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from manyhands.errors import UnknownNameError, UserError
from manyhands.robots.base import RobotHand

HandBuilder = Callable[..., RobotHand]

# The hands that ship with manyhands.
BUILTIN_HANDS: dict[str, str] = {
    "customized": "manyhands.robots.customized:build_customized_hand",
    "allegro": "manyhands.robots.allegro:build_allegro",
    "svh": "manyhands.robots.svh:build_svh",
    "adroit": "manyhands.robots.adroit:build_adroit",
    "shadow": "manyhands.robots.shadow:build_shadow",
    "xarm6_allegro": "manyhands.robots.xarm6:build_xarm6_allegro",
}

_BUILDERS: dict[str, str | HandBuilder] = dict(BUILTIN_HANDS)


def register_hand(name: str, builder: str | HandBuilder, overwrite: bool = False) -> None:
    """Register ``builder(**kwargs) -> RobotHand`` (a callable or a ``"module:function"`` string) as ``name``."""
    if name in _BUILDERS and not overwrite:
        raise UserError(f"a hand named {name!r} is already registered")
    if isinstance(builder, str) and builder.count(":") != 1:
        raise UserError(f"hand builder {builder!r} is not of the form 'module:function'")
    _BUILDERS[name] = builder


def unregister_hand(name: str) -> None:
    """Forget a registered hand; a built-in one goes back to the builder it ships with."""
    if name not in _BUILDERS:
        raise UnknownNameError(f"unknown hand {name!r}; registered hands: {', '.join(_BUILDERS)}")
    if name in BUILTIN_HANDS:
        _BUILDERS[name] = BUILTIN_HANDS[name]
    else:
        del _BUILDERS[name]


def list_hands() -> list[str]:
    """Names of every registered hand."""
    return list(_BUILDERS)


def load_builder(entry_point: str) -> HandBuilder:
    """The function an entry-point string ``"module:function"`` names (its module imported now)."""
    module_name, attr = entry_point.split(":")
    return getattr(importlib.import_module(module_name), attr)


def build_hand(name: str, **kwargs) -> RobotHand:
    """Build a fresh :class:`RobotHand` by name (kwargs go to its builder)."""
    if name not in _BUILDERS:
        raise UnknownNameError(f"unknown hand {name!r}; registered hands: {', '.join(_BUILDERS)}")
    builder = _BUILDERS[name]
    if isinstance(builder, str):
        builder = load_builder(builder)
    return builder(**kwargs)
