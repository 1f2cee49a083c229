"""Output files that are complete or absent: written under a temporary name, then renamed.

Every command that writes a file the user asked for goes through
:func:`atomic_output`, so an error (or a kill) part-way never leaves a half-written
file under the final name, and an existing file is replaced only by a complete one.
:func:`output_dir` is the one check of an ``--out`` folder.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from manyhands.errors import UserError


def fsync_path(path: Path) -> None:
    """Flush a file (or a folder's entries) to disk; a file system that cannot is left as it is."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_durably(tmp: Path, final: Path, overwrite: bool = True) -> Path:
    """fsync ``tmp``, rename it to ``final`` (atomic on one file system), fsync the folder.

    ``overwrite=False`` never replaces an existing ``final`` (FileExistsError; ``tmp`` stays).
    """
    fsync_path(tmp)
    if overwrite:
        os.replace(tmp, final)
    else:
        _rename_no_replace(Path(tmp), Path(final))
    fsync_path(final.parent)
    return final


def _rename_no_replace(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` to ``final`` unless ``final`` exists, with no window for a race."""
    # os.replace (rename(2)) silently replaces; a hard link claims the name atomically or fails.
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise FileExistsError(f"{final} exists; it is never replaced") from None
    except OSError:
        # No hard links on this file system (FAT, some network mounts): claim the name with an
        # exclusive create, then replace that (our own, empty) placeholder.
        try:
            os.close(os.open(final, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            raise FileExistsError(f"{final} exists; it is never replaced") from None
        os.replace(tmp, final)
        return
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_output(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it becomes ``path``, on error it is removed.

    The temporary name keeps ``path``'s suffix (``x.tmp-123.png``), so writers that
    pick a format by suffix (imageio, matplotlib) work unchanged. A writer that
    produced no file, or an empty one, is an error: nothing is renamed.
    """
    final = Path(path)
    if final.is_dir():
        raise UserError(f"{final} is a folder; give a file name")
    if not overwrite and final.exists():
        raise UserError(f"{final} exists; it is never overwritten (choose another name)")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.stem}.tmp-{os.getpid()}{final.suffix}")
    try:
        yield tmp
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise UserError(f"{final}: nothing was written")
        replace_durably(tmp, final, overwrite=overwrite)
    finally:
        tmp.unlink(missing_ok=True)


def output_dir(path: str | Path) -> Path:
    """Check an ``--out`` folder (it may exist; a file there is refused) and create it."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is an existing file; give a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


@contextlib.contextmanager
def removed_if_left_empty(path: str | Path) -> Iterator[Path]:
    """Create the folder ``path``; if the block fails and the folder is still empty, remove it again."""
    out = Path(path)
    existed = out.exists()
    output_dir(out)
    try:
        yield out
    except BaseException:
        if not existed and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise
