"""Registry of robot hands: pick a hand by name, build it fresh each time."""

from __future__ import annotations

from collections.abc import Callable

from manyhands.errors import UnknownNameError, UserError
from manyhands.robots.base import RobotHand

HandBuilder = Callable[..., RobotHand]

_BUILDERS: dict[str, HandBuilder] = {}
_BUILTINS_LOADED = False


def register_hand(name: str, builder: HandBuilder, overwrite: bool = False) -> None:
    """Register ``builder(**kwargs) -> RobotHand`` under ``name``."""
    if name in _BUILDERS and not overwrite:
        raise UserError(f"a hand named {name!r} is already registered")
    _BUILDERS[name] = builder


def _load_builtins() -> None:
    # Imported lazily so that `import manyhands` stays cheap and the modules can
    # register themselves without an import cycle.
    global _BUILTINS_LOADED
    if _BUILTINS_LOADED:
        return
    _BUILTINS_LOADED = True
    from manyhands.robots import builtin  # noqa: F401  (registers the built-in hands)


def list_hands() -> list[str]:
    """Names of every registered hand."""
    _load_builtins()
    return list(_BUILDERS)


def build_hand(name: str, **kwargs) -> RobotHand:
    """Build a fresh :class:`RobotHand` by name (kwargs go to its builder)."""
    _load_builtins()
    if name not in _BUILDERS:
        raise UnknownNameError(f"unknown hand {name!r}; registered hands: {', '.join(_BUILDERS)}")
    return _BUILDERS[name](**kwargs)
