"""HDF5 plumbing shared by the formats: appendable per-step datasets, atomic finish, safe open.

Every format here follows one pattern: write ``NAME.partial.h5`` while recording,
append rows to chunked, resizable datasets, then flush, fsync and atomically rename
to ``NAME.h5`` when done. A crash leaves only the partial file behind; a file under
its final name was always written completely, and the rename never replaces an
existing file unless asked to. Only numbers, booleans and short byte strings are
stored (never pickles).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from manyhands.errors import UserError
from manyhands.files import replace_durably

PARTIAL_SUFFIX = ".partial.h5"
# Rows per HDF5 chunk; also how many rows are buffered in memory between writes,
# so an append costs a dict insert and a crash loses at most about this many rows
# of the (already unfinished) partial file.
DEFAULT_CHUNK = 64
# Fast, standard compression (readable by any HDF5 tool), and a checksum per chunk
# so flipped bits on disk are an error when read, never silently wrong numbers.
COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True, "fletcher32": True}
STRING_BYTES = 16


def partial_path(path: Path) -> Path:
    """Where ``path`` lives while it is written: ``x.h5`` -> ``x.partial.h5``."""
    path = Path(path)
    stem = path.name.removesuffix(".h5")
    return path.with_name(stem + PARTIAL_SUFFIX)


def is_partial(path: Path) -> bool:
    """Whether a file name is that of an unfinished recording."""
    return Path(path).name.endswith(PARTIAL_SUFFIX)


def to_json(value: Any, what: str) -> str:
    """JSON text of ``value`` (numpy arrays and scalars become lists and numbers)."""

    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"{type(obj).__name__} is not JSON-serializable")

    try:
        return json.dumps(value, default=default, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{what} must be JSON-serializable: {exc}") from exc


def row_array(value: Any) -> np.ndarray:
    """One step's value as an array with a storable dtype."""
    if isinstance(value, (str, bytes)):
        return np.asarray(value.encode() if isinstance(value, str) else value, dtype=f"S{STRING_BYTES}")
    arr = np.asarray(value)
    if arr.dtype.kind in "US":
        return arr.astype(f"S{STRING_BYTES}")
    if arr.dtype.kind not in "biuf":
        raise UserError(f"cannot store a value of dtype {arr.dtype} (numbers, booleans and short strings only)")
    return arr


class RowAppender:
    """Per-step datasets in one HDF5 group, named and shaped by the first row, written in chunks.

    Every later row must carry the same names with the same shapes; values are
    cast to the dtype of the first row (python floats are float64, ints int64).
    A full buffer is written one dataset per later ``append`` (a dozen datasets at
    once would take a live loop's whole budget for one frame,
    docs/teleop/README.md#episode-files-runs-and-crashes); ``flush`` writes
    everything. Until then the datasets may differ in length by up to one buffer.
    """

    def __init__(self, group: h5py.Group, chunk: int = DEFAULT_CHUNK) -> None:
        self.group = group
        self.chunk = max(1, int(chunk))
        self.specs: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        self._buffer: dict[str, list[np.ndarray]] = {}
        self._staged: list[tuple[str, np.ndarray]] = []  # full buffers waiting for their turn to be written
        self.n_rows = 0  # rows appended (written or buffered)

    def declare(self, template: Mapping[str, Any]) -> None:
        """Create the (empty) datasets with the names, shapes and dtypes of a template row."""
        if self.specs:
            raise UserError("the datasets are already declared")
        arrays = {name: row_array(value) for name, value in template.items()}
        if not arrays:
            raise UserError("a row needs at least one field")
        self.specs = {name: (a.shape, a.dtype) for name, a in arrays.items()}
        self._buffer = {name: [] for name in arrays}
        for name, (shape, dtype) in self.specs.items():
            self.group.create_dataset(
                name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                chunks=(self.chunk,) + shape, **COMPRESSION,
            )

    def append(self, row: Mapping[str, Any]) -> None:
        """Buffer one row; write the buffer once it holds a chunk."""
        arrays = {name: row_array(value) for name, value in row.items()}
        if not self.specs:
            self.declare(arrays)
        missing = sorted(set(self.specs) - set(arrays))
        extra = sorted(set(arrays) - set(self.specs))
        if missing or extra:
            raise UserError(
                f"row {self.n_rows}: fields differ from the first row (missing {missing}, unexpected {extra})"
            )
        for name, a in arrays.items():
            shape, dtype = self.specs[name]
            if a.shape != shape:
                raise UserError(f"row {self.n_rows}: field {name!r} has shape {a.shape}, earlier rows {shape}")
            # Always a copy: callers reuse their buffers between rows (e.g. an mj_getState array).
            self._buffer[name].append(np.array(a, dtype=dtype, copy=True))
        self.n_rows += 1
        if self._staged:
            self._write_next()
        if len(next(iter(self._buffer.values()))) >= self.chunk:
            self._stage()

    def write_columns(self, columns: Mapping[str, np.ndarray]) -> None:
        """Append whole (n, ...) columns of the declared fields at once (after ``flush``; e.g. from a step log)."""
        self.flush()
        n = {len(c) for c in columns.values()}
        if columns.keys() != self.specs.keys() or len(n) != 1:
            raise UserError("columns must hold every declared field, all of one length")
        for name, column in columns.items():
            shape, dtype = self.specs[name]
            dataset = self.group[name]
            start = dataset.shape[0]
            dataset.resize(start + len(column), axis=0)
            dataset[start:] = np.asarray(column, dtype=dtype).reshape((len(column),) + shape)
        self.n_rows += n.pop()

    def flush(self) -> None:
        """Write every buffered row to the file."""
        self._stage()
        while self._staged:
            self._write_next()

    def _stage(self) -> None:
        """Move the buffer into the write queue."""
        if not self._buffer or not next(iter(self._buffer.values())):
            return
        while self._staged:  # an earlier buffer still queued: write it first, keeping row order
            self._write_next()
        for name, rows in self._buffer.items():
            self._staged.append((name, np.stack(rows)))
            rows.clear()

    def _write_next(self) -> None:
        name, block = self._staged.pop(0)
        dataset = self.group[name]
        start = dataset.shape[0]
        dataset.resize(start + len(block), axis=0)
        dataset[start:] = block


def finish_atomically(partial: Path, final: Path, overwrite: bool = False) -> Path:
    """fsync a closed partial file and rename it to its final name; an existing one is kept (FileExistsError)."""
    try:
        return replace_durably(partial, final, overwrite=overwrite)
    except FileExistsError as exc:
        raise FileExistsError(f"{final} exists and is never replaced; the recording stays in {partial}") from exc


def open_for_reading(path: Path, what: str) -> h5py.File:
    """Open an HDF5 file read-only; a missing file is FileNotFoundError, a corrupt one UserError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{path} is not a readable {what}: the HDF5 file is corrupt or truncated ({exc})") from exc


def check_schema(file: h5py.File, path: Path, schema: str, supported: int, what: str) -> int:
    """Check a file's schema name and version attributes; returns the version."""
    name = file.attrs.get("schema")
    if isinstance(name, bytes):
        name = name.decode()
    if name != schema:
        raise UserError(f"{path} is not a {what}: schema attribute is {name!r}, expected {schema!r}")
    try:
        version = int(file.attrs["schema_version"])
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path} has no valid schema_version attribute") from exc
    if version < 1 or version > supported:
        raise UserError(f"{path} has {what} schema version {version}; this manyhands reads versions 1..{supported}")
    return version


def read_json_attr(file: h5py.File | h5py.Group, name: str, path: Path) -> Any:
    """Decode a JSON text attribute, naming the file and attribute when it is broken."""
    try:
        raw = file.attrs[name]
    except KeyError as exc:
        raise UserError(f"{path} lacks the {name!r} attribute") from exc
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        return json.loads(str(raw))
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: attribute {name!r} is not valid JSON ({exc})") from exc
