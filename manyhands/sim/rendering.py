"""Offscreen rendering that works on a machine without a display: the one place that picks MuJoCo's GL backend.

MuJoCo reads ``MUJOCO_GL`` when it is imported and, unset, uses GLFW, which needs
a display: headless it ends in ``gladLoadGL error``. :func:`choose_gl_backend`
keeps a ``MUJOCO_GL`` the user set, leaves GLFW where there is a display, and
otherwise tries EGL, then OSMesa, each in a subprocess (a failed context can take
the process down with it). Every command that renders calls it (through
:func:`offscreen_renderer` or directly, before importing MuJoCo).
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from functools import cache

from manyhands.errors import UserError

# Headless backends in the order tried: EGL (GPU or Mesa's llvmpipe), then OSMesa (CPU only).
HEADLESS_BACKENDS = ("egl", "osmesa")
# Image sizes offscreen rendering accepts (px per side): a picture needs at least
# a few pixels, and GL framebuffers beyond 4096 px fail on common drivers.
MIN_SIZE, MAX_SIZE = 16, 4096
NO_BACKEND = (
    "offscreen rendering needs EGL or OSMesa and neither works here: install one "
    "(Debian/Ubuntu: apt install libegl1, or libosmesa6) and set MUJOCO_GL=egl (or osmesa), "
    "or run with a display (DISPLAY)"
)
_PROBE = (
    "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
    "r = mujoco.Renderer(m, 16, 16); r.render(); r.close()"
)


def probe_backend(backend: str, timeout: float = 60.0) -> bool:
    """Whether MuJoCo can render offscreen with ``MUJOCO_GL=backend`` (tried in a subprocess)."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}  # MuJoCo needs the two to agree
    try:
        result = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=timeout,
                                check=False)  # a failure is an answer, not an error
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


def _has_display() -> bool:
    if sys.platform != "linux":
        return True  # macOS and Windows render offscreen through their own context
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@cache
def choose_gl_backend() -> str | None:
    """Set ``MUJOCO_GL`` for offscreen rendering if it is unset; return the backend (None: MuJoCo's default).

    Raises :class:`UserError` (one line saying what to install or set) where no
    backend works. The answer is cached for the process, and ``MUJOCO_GL`` is
    inherited by worker processes.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    if _has_display():
        return None
    # A PyOpenGL platform the user chose is tried first (MuJoCo refuses a backend that disagrees with it).
    preferred = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    for backend in sorted(HEADLESS_BACKENDS, key=lambda b: b != preferred):
        if probe_backend(backend):
            os.environ["MUJOCO_GL"] = backend
            _reload_mujoco_gl_context()
            return backend
    raise UserError(NO_BACKEND)


def _reload_mujoco_gl_context() -> None:
    # MuJoCo imported before MUJOCO_GL was set picked GLFW; its Renderer looks the
    # context class up in this module at each construction, so a reload switches it.
    module = sys.modules.get("mujoco.rendering.classic.gl_context")
    if module is not None:
        if os.environ.get("PYOPENGL_PLATFORM", "").lower() != os.environ["MUJOCO_GL"]:
            os.environ.pop("PYOPENGL_PLATFORM", None)  # MuJoCo's backend module sets it to match
        importlib.reload(module)


def check_image_size(width: int, height: int, what: str = "--width/--height") -> tuple[int, int]:
    """Refuse an image size outside ``MIN_SIZE..MAX_SIZE`` px per side (one line naming the range)."""
    for value in (width, height):
        if not isinstance(value, int) or isinstance(value, bool) or not MIN_SIZE <= value <= MAX_SIZE:
            raise UserError(f"{what} must be whole numbers of pixels from {MIN_SIZE} to {MAX_SIZE}, "
                            f"got {width} x {height}")
    return width, height


def offscreen_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` on a working headless backend; a GL that fails to start is one line, not a traceback."""
    check_image_size(width, height, "render size")
    choose_gl_backend()
    import mujoco

    try:
        return mujoco.Renderer(model, height, width)
    except (mujoco.FatalError, ImportError, RuntimeError) as exc:
        backend = os.environ.get("MUJOCO_GL") or "glfw (MUJOCO_GL unset)"
        raise UserError(f"MuJoCo cannot render offscreen with {backend}: {exc}. {NO_BACKEND}") from exc
