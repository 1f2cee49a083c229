"""Type checks of the add-a-hand YAML's fields: each value is what its key needs, or one line says what is wrong.

YAML gives whatever the user typed: a string where a list is expected would be
iterated letter by letter (``no joint named 'r'``), ``multiplier: abc`` would
reach MuJoCo. :mod:`manyhands.robots.from_yaml` reads every field through these.
"""

from __future__ import annotations

import math
from typing import Any

from manyhands.errors import UserError


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def text(value: Any, what: str) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value:
        raise UserError(f"{what} must be a name (text), got {_shown(value)}")
    return value


def optional_text(value: Any, what: str) -> str | None:
    """A non-empty string, or None where the key is absent."""
    return None if value is None else text(value, what)


def names(value: Any, what: str) -> tuple[str, ...]:
    """A list of names (absent: empty); a single string is refused, not split into letters."""
    if value is None:
        return ()
    if not isinstance(value, list | tuple):
        raise UserError(f"{what} must be a list of names, e.g. [a, b], got {_shown(value)}")
    return tuple(text(v, f"{what}[{i}]") for i, v in enumerate(value))


def number(value: Any, what: str) -> float:
    """A finite number (YAML reads ``1e-3`` as a string: a string that is a number is accepted)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise UserError(f"{what} must be a finite number, got {_shown(value)}")
    return float(value)


def whole_number(value: Any, what: str) -> int:
    """An integer (not a bool, not a float)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{what} must be a whole number, got {_shown(value)}")
    return value


def flag(value: Any, what: str) -> bool:
    """true or false."""
    if not isinstance(value, bool):
        raise UserError(f"{what} must be true or false, got {_shown(value)}")
    return value


def vec3(value: Any, what: str) -> tuple[float, float, float]:
    """Three finite numbers."""
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise UserError(f"{what}: expected three numbers, got {_shown(value)}")
    return tuple(number(v, what) for v in value)  # type: ignore[return-value]


def mapping(value: Any, what: str, keys: set[str] | None = None) -> dict[str, Any]:
    """A mapping (absent: empty) whose keys are among ``keys`` (None: any names)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise UserError(f"{what} must be a mapping (key: value), got {_shown(value)}")
    bad = sorted(str(k) for k in value if not isinstance(k, str) or (keys is not None and k not in keys))
    if bad:
        allowed = f" (allowed: {', '.join(sorted(keys))})" if keys is not None else ""
        raise UserError(f"{what}: unknown keys {bad}{allowed}")
    return value


def items(value: Any, what: str) -> list[Any]:
    """A list (absent: empty)."""
    if value is None:
        return []
    if not isinstance(value, list):
        raise UserError(f"{what} must be a list, got {_shown(value)}")
    return value
