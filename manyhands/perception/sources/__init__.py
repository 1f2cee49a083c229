"""Camera and landmark sources behind one interface, and the ``SPEC`` strings that name them.

``open_source("webcam:0")`` and friends return an open :class:`Source`. Built-in
forms (``PREFIX[:ARG]``):

=====================  ===================================================
``webcam[:N]``         OpenCV camera N (default 0), RGB
``video:PATH``         a video file, timestamps from its frame rate
``record3d[:N]``       iPhone/iPad RGB-D over USB via Record3D (device N)
``realsense[:SERIAL]`` Intel RealSense RGB + aligned depth
``keypoints:PATH``     a recorded landmark stream (yields LandmarkFrames)
=====================  ===================================================

A bare existing path works too: ``*.h5`` is a landmark stream, anything else a
video. Other modules add forms with :func:`register_source` (the scripted
operator registers ``operator``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from manyhands.errors import UserError
from manyhands.perception.sources.base import (
    FrameSource,
    LandmarkSource,
    Source,
    SourceDisconnected,
    SourceError,
    SourceUnavailable,
    import_optional,
)
from manyhands.perception.sources.landmark_source import LandmarkStreamSource
from manyhands.perception.sources.opencv import VideoFileSource, WebcamSource
from manyhands.perception.sources.realsense_source import RealSenseSource
from manyhands.perception.sources.record3d_source import Record3DSource

SourceFactory = Callable[[str], Source]  # gets the text after "PREFIX:" ("" when there is none)


@dataclass(frozen=True)
class _Entry:
    factory: SourceFactory
    usage: str
    help: str


_REGISTRY: dict[str, _Entry] = {}


def register_source(prefix: str, factory: SourceFactory, usage: str = "", help: str = "",
                    replace: bool = False) -> None:
    """Make ``PREFIX[:ARG]`` specs build a source with ``factory(ARG)``."""
    if not prefix.isidentifier():
        raise UserError(f"source prefix {prefix!r} must be a plain word")
    if prefix in _REGISTRY and not replace:
        raise UserError(f"source prefix {prefix!r} is already registered")
    _REGISTRY[prefix] = _Entry(factory, usage or prefix, help)


def registered_sources() -> dict[str, str]:
    """Usage string -> help of every registered source form."""
    return {entry.usage: entry.help for entry in _REGISTRY.values()}


def make_source(spec: str | Path) -> Source:
    """Build (not open) the source a spec names (a Path is taken as a bare path)."""
    spec = str(spec)
    prefix, _sep, arg = spec.partition(":")
    entry = _REGISTRY.get(prefix)
    if entry is not None:
        return entry.factory(arg)
    path = Path(spec)
    if path.is_file():  # a bare path: guess from the extension
        return LandmarkStreamSource(path) if path.suffix in (".h5", ".hdf5") else VideoFileSource(path)
    forms = ", ".join(sorted(e.usage for e in _REGISTRY.values()))
    raise UserError(f"unknown source {spec!r}: use one of {forms}, or the path of an existing file")


def open_source(spec: str | Path) -> Source:
    """Build and open the source a spec names (``with open_source(spec) as src:`` closes it)."""
    return make_source(spec).open()


def _need(arg: str, form: str) -> str:
    if not arg:
        raise UserError(f"source form {form} needs its argument")
    return arg


def _int_arg(arg: str, form: str, default: int = 0) -> int:
    if not arg:
        return default
    try:
        return int(arg)
    except ValueError as exc:
        raise UserError(f"source form {form}: {arg!r} is not an integer") from exc


register_source("webcam", lambda a: WebcamSource(_int_arg(a, "webcam[:N]")), "webcam[:N]", "OpenCV camera N")
register_source("video", lambda a: VideoFileSource(_need(a, "video:PATH")), "video:PATH", "a video file")
register_source("record3d", lambda a: Record3DSource(_int_arg(a, "record3d[:N]")), "record3d[:N]",
                "iPhone/iPad RGB-D via the Record3D app (USB)")
register_source("realsense", lambda a: RealSenseSource(a or None), "realsense[:SERIAL]",
                "Intel RealSense, depth aligned to colour")
register_source("keypoints", lambda a: LandmarkStreamSource(_need(a, "keypoints:PATH")), "keypoints:PATH",
                "a recorded landmark stream (.h5)")

__all__ = [
    "FrameSource", "LandmarkSource", "LandmarkStreamSource", "RealSenseSource", "Record3DSource", "Source",
    "SourceDisconnected", "SourceError", "SourceFactory", "SourceUnavailable", "VideoFileSource",
    "WebcamSource", "import_optional", "make_source", "open_source", "register_source", "registered_sources",
]
