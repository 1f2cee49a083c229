"""The one YAML reader of manyhands: bounded in size and alias use, its errors one short line.

``yaml.safe_load`` builds no objects, but it still expands aliases: nine nested
anchors of nine aliases each (a "billion laughs" file of 300 bytes) make a
structure whose ``repr`` in an error message runs to megabytes. Config files
need no aliases to speak of, so :func:`load_yaml` allows a few, refuses files
over ``MAX_YAML_BYTES`` and reports a parse error by its problem and line only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from manyhands.errors import UserError

MAX_YAML_BYTES = 1 << 20  # hand and retarget configs are a few kB
MAX_ALIASES = 50  # a hand-written config reuses a block a few times at most


class _BoundedLoader(yaml.SafeLoader):
    """A SafeLoader that counts alias references and stops past ``MAX_ALIASES``."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._aliases = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        """Compose the next node, counting it if it is an alias (``*name``)."""
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                mark = self.peek_event().start_mark
                raise UserError(f"more than {MAX_ALIASES} aliases (*name) near line {mark.line + 1}; "
                                "write the values out")
        return super().compose_node(parent, index)


def parse_yaml(text: str, what: str = "YAML") -> Any:
    """Parse YAML text with the bounded safe loader; errors are :class:`UserError` naming ``what``."""
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    except UserError as exc:
        raise UserError(f"{what}: {exc}") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = " ".join(str(exc.problem or exc.context or "malformed").split())[:120]
        raise UserError(f"{what} is not valid YAML: {problem}{where}") from None
    except yaml.YAMLError as exc:
        raise UserError(f"{what} is not valid YAML: {' '.join(str(exc).split())[:160]}") from None
    finally:
        loader.dispose()


def load_yaml(path: str | Path, what: str = "config file") -> Any:
    """Read a YAML file (at most ``MAX_YAML_BYTES``, UTF-8) with :func:`parse_yaml`."""
    path = Path(path)
    label = f"{what} {str(path)!r}"
    if not path.is_file():
        if path.is_dir():
            raise UserError(f"{label} is a folder, not a YAML file")
        raise UserError(f"{label} does not exist")
    size = path.stat().st_size
    if size > MAX_YAML_BYTES:
        raise UserError(f"{label} is {size} bytes; a config file is at most {MAX_YAML_BYTES}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{label} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return parse_yaml(text, label)
