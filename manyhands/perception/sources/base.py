"""The one interface every source implements: open, read until None, close.

Two kinds of source share it. A :class:`FrameSource` yields
:class:`~manyhands.perception.types.CameraFrame` (webcam, video file, Record3D,
RealSense); a :class:`LandmarkSource` yields
:class:`~manyhands.perception.types.LandmarkFrame` directly (a recorded landmark
stream, the scripted operator), so the live loop skips the detector for it.

Errors, chosen so the live loop can tell them apart:

* ``read()`` returning ``None`` is the normal end of the stream (a video ends).
* :class:`SourceDisconnected` is raised by ``read()`` when a live device stops
  delivering (unplugged, the app stopped streaming, frames time out). A lost
  device is not a frame, so no frame is flagged "lost": the loop catches the
  error, holds the robot still and may reopen the source.
* :class:`SourceUnavailable` is raised by ``open()`` when the package or the
  device is missing, with a one-line message saying what to do.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Iterator
from types import ModuleType
from typing import ClassVar, Generic, Literal, Self, TypeVar

import numpy as np

from manyhands.errors import UserError
from manyhands.perception.types import CameraFrame, LandmarkFrame

T = TypeVar("T", CameraFrame, LandmarkFrame)


class SourceError(RuntimeError):
    """Base class of the errors a source raises."""


class SourceUnavailable(SourceError, UserError):
    """The source cannot be opened: its package is not installed or no device is connected.

    Also a :class:`UserError`: the CLI says what to do in one line, no traceback.
    """


class SourceDisconnected(SourceError):
    """A live source stopped delivering frames while it was open."""


def import_optional(module: str, pip_name: str | None = None) -> ModuleType:
    """Import an optional dependency, or raise :class:`SourceUnavailable` saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise SourceUnavailable(f"{module} is not installed: pip install {pip_name or module}") from exc


class Source(ABC, Generic[T]):
    """A stream of frames: ``open()``, ``read()`` until it returns None, ``close()``.

    Subclasses implement ``_open``, ``_read`` and ``_close``; this class makes
    ``open``/``close`` idempotent, refuses reads on a closed source, and provides
    the context manager and iteration. ``fps`` and ``intrinsics`` are None where
    unknown (intrinsics of a device are known once it is open).
    """

    kind: ClassVar[Literal["camera", "landmarks"]]

    def __init__(self) -> None:
        self._is_open = False

    @property
    def is_open(self) -> bool:
        """Whether ``open()`` succeeded and ``close()`` was not called since."""
        return self._is_open

    @property
    def fps(self) -> float | None:
        """Nominal frame rate (Hz), None where unknown."""
        return None

    @property
    def intrinsics(self) -> np.ndarray | None:
        """(3, 3) pinhole K of the colour image, None where unknown."""
        return None

    def open(self) -> Self:
        """Open the source (a no-op if already open); returns self."""
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def read(self) -> T | None:
        """The next frame, or None at the end of the stream; raises SourceDisconnected on a lost device."""
        if not self._is_open:
            raise SourceError(f"{type(self).__name__} is not open: call open() first")
        return self._read()

    def close(self) -> None:
        """Release the device or file (a no-op if not open)."""
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[T]:
        while (frame := self.read()) is not None:
            yield frame

    @abstractmethod
    def _open(self) -> None:
        """Acquire the device or file; raise SourceUnavailable with a clear message if it cannot."""

    @abstractmethod
    def _read(self) -> T | None:
        """Return the next frame (None at the end)."""

    @abstractmethod
    def _close(self) -> None:
        """Release what ``_open`` acquired."""


class FrameSource(Source[CameraFrame]):
    """A source of camera frames (RGB, optional depth in metres, optional intrinsics)."""

    kind = "camera"


class LandmarkSource(Source[LandmarkFrame]):
    """A source of landmark frames: what the detector would output, without a camera."""

    kind = "landmarks"
