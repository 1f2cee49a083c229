"""An append-only log of fixed-size binary rows: what of a recording survives a hard kill.

An HDF5 file that is open for writing when its process dies is usually unreadable
(its metadata is in the library's cache), and writing HDF5 datasets on a live
loop's frame path costs too much of a frame (docs/teleop/README.md#episode-files-runs-and-crashes).
A recorder therefore appends its rows to
this log, twice a second, with one ``os.write`` of raw bytes (no library
state: what the kernel has is the file, whatever kills the process), and builds
the HDF5 datasets from it when the recording ends.

Layout: the line ``manyhands-steps 1``, one line of JSON
(``{"fields": [[name, numpy dtype string, shape], ...]}``), then the rows, each a
record of a packed numpy structured dtype of those fields. A write cut short by
a crash leaves a torn last record, which :func:`read_step_log` drops.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from manyhands.errors import UserError

MAGIC = b"manyhands-steps 1\n"
SUFFIX = ".steps"


def log_path(partial: Path) -> Path:
    """The log beside a partial HDF5 file: ``x.partial.h5`` -> ``x.partial.steps``."""
    return Path(partial).with_suffix(SUFFIX)


def _record_dtype(fields: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> np.dtype:
    return np.dtype([(name, dtype, shape) for name, (shape, dtype) in fields.items()])


class StepLogWriter:
    """Append rows (dicts of equally shaped arrays per field) to a new log file at ``path``."""

    def __init__(self, path: str | Path, fields: Mapping[str, tuple[tuple[int, ...], np.dtype]]) -> None:
        self.path = Path(path)
        self.dtype = _record_dtype(fields)
        header = json.dumps({"fields": [[name, np.dtype(dtype).str, list(shape)]
                                        for name, (shape, dtype) in fields.items()]})
        # O_EXCL: never append to (or replace) another recording's log.
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        self.n_rows = 0
        self._write(MAGIC + header.encode() + b"\n")

    def _write(self, data: bytes) -> None:
        assert self._fd is not None
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def append(self, columns: Mapping[str, np.ndarray]) -> None:
        """Append ``n`` rows given as one (n, ...) array per field, with one write."""
        if self._fd is None:
            raise UserError(f"{self.path}: the step log is closed")
        n = len(next(iter(columns.values())))
        if n == 0:
            return
        records = np.empty(n, self.dtype)
        for name in self.dtype.names:
            records[name] = columns[name]
        self._write(records.tobytes())
        self.n_rows += n

    def close(self) -> None:
        """Close the file (what was appended stays)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_step_log(path: str | Path) -> dict[str, np.ndarray]:
    """Every complete row of a log, one (T, ...) array per field; UserError naming the file if it is no log."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise UserError(f"{path}: cannot read the step log ({exc})") from exc
    if not data.startswith(MAGIC):
        raise UserError(f"{path} is not a manyhands step log")
    end = data.find(b"\n", len(MAGIC))
    if end < 0:
        return {}  # killed while writing the header: no rows yet
    try:
        fields = json.loads(data[len(MAGIC):end])["fields"]
        dtype = np.dtype([(str(name), np.dtype(kind), tuple(shape)) for name, kind, shape in fields])
    except (ValueError, TypeError, KeyError) as exc:
        raise UserError(f"{path}: the step log's header is broken ({exc})") from exc
    if dtype.hasobject:
        raise UserError(f"{path}: the step log declares object fields")
    if not dtype.names or dtype.itemsize == 0:
        raise UserError(f"{path}: the step log declares no fields")
    body = memoryview(data)[end + 1:]
    n = len(body) // dtype.itemsize  # a torn last record (a write cut by the crash) is dropped
    records = np.frombuffer(body[: n * dtype.itemsize], dtype)
    return {name: np.ascontiguousarray(records[name]) for name in dtype.names}
