"""Where manyhands writes files nobody asked for: under the user's cache folder, never the package or the cwd.

Two libraries write such files by themselves: numba caches compiled functions
(``cache=True``) beside their source, inside the installed package, and MuJoCo
appends its warnings to ``MUJOCO_LOG.TXT`` in the working folder. Both are sent
to :func:`cache_dir` instead; a value the user set (``NUMBA_CACHE_DIR``) is kept.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """``$MANYHANDS_CACHE``, else ``$XDG_CACHE_HOME/manyhands``, else ``~/.cache/manyhands``."""
    if os.environ.get("MANYHANDS_CACHE"):
        return Path(os.environ["MANYHANDS_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "manyhands"


def set_numba_cache_dir() -> None:
    """Point numba's cache at ``cache_dir()/numba`` unless ``NUMBA_CACHE_DIR`` is set already.

    numba reads the variable when it is first imported, so this runs in
    ``manyhands/__init__.py``, before any module imports numba.
    """
    if not os.environ.get("NUMBA_CACHE_DIR"):
        os.environ["NUMBA_CACHE_DIR"] = str(cache_dir() / "numba")


def route_mujoco_log() -> Path | None:
    """Send MuJoCo's log file to ``cache_dir()/MUJOCO_LOG.TXT`` (warnings still reach the console).

    A log file someone else configured is kept. Returns the log's path, or None
    where the cache folder cannot be made: then MuJoCo only prints, rather than
    write into the working folder.
    """
    import mujoco

    config = mujoco.MjLogConfig.get()
    if config.logfile != "MUJOCO_LOG.TXT":  # not MuJoCo's default (relative to the cwd)
        return Path(config.logfile) if config.logto_file else None
    path = cache_dir() / "MUJOCO_LOG.TXT"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        config.logfile = str(path)
    except OSError:
        config.logto_file = False
        path = None
    config.set()
    return path
