"""The console's static files (the pages, their scripts, three.js), served only from inside the static folder.

A request names a file by a relative path; the server never builds a filesystem
path from it. At start, :class:`StaticFiles` walks the folder and keeps every
regular file whose *resolved* path lies inside the resolved folder (a symlink
that leads out of it is left out) and whose parts are plain names (no hidden
files). A request is then a lookup in that table: an absolute part (``//etc``,
``%2Fetc``), a dot segment (``..``, ``%2e%2e``), a backslash, a NUL, a hidden
name or an over-long path is simply not a key, and gets 404. Before a file is
read it is resolved once more, so a file swapped for a symlink after start is
refused too.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)
MAX_PATH_CHARS = 256  # the longest static path is under 40 characters
MAX_FILES = 1000  # the folder holds a handful; a runaway walk stops here
CONTENT_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".txt": "text/plain"}


def plain_name(part: str) -> bool:
    """Whether one path part is an ordinary file or folder name (not empty, not hidden, no separators)."""
    return (bool(part) and not part.startswith(".") and "\\" not in part and "/" not in part and "\x00" not in part
            and ":" not in part)


class StaticFiles:
    """The files under one folder, by relative POSIX path (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve(strict=True)
        if not self.root.is_dir():
            raise NotADirectoryError(f"the static folder {self.root} is not a folder")
        self.files: dict[str, Path] = {}
        for folder, dirs, names in os.walk(self.root):  # os.walk does not follow symlinked folders
            dirs[:] = sorted(d for d in dirs if plain_name(d))
            for name in sorted(names):
                path = Path(folder) / name
                rel = path.relative_to(self.root)
                if not all(plain_name(p) for p in rel.parts) or not self._inside(path):
                    continue
                self.files[rel.as_posix()] = path
                if len(self.files) >= MAX_FILES:
                    return

    def _inside(self, path: Path) -> bool:
        try:
            resolved = path.resolve(strict=True)
        except (OSError, RuntimeError):  # a dangling link or a link loop
            return False
        return resolved.is_relative_to(self.root) and resolved.is_file()

    def lookup(self, requested: str) -> Path | None:
        """The file a request names, or None (not one of the folder's files, or no longer inside it)."""
        if len(requested) > MAX_PATH_CHARS:
            return None
        path = self.files.get(requested)
        if path is None or not self._inside(path):
            return None
        return path

    def read(self, requested: str) -> bytes | None:
        """The bytes of the file a request names, or None (see :meth:`lookup`)."""
        path = self.lookup(requested)
        if path is None:
            return None
        try:
            return path.read_bytes()
        except OSError as exc:  # removed or unreadable since start: a missing file, not a server error
            log.warning("static file %s could not be read: %s", requested, exc)
            return None

    @staticmethod
    def content_type(requested: str) -> str:
        """The Content-Type for a static path, by its suffix."""
        return CONTENT_TYPES.get(Path(requested).suffix, "application/octet-stream")
