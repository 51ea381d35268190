"""Files written so that a reader never sees half of one, and a crash never loses the old one.

Every result file of vimd (metrics, tables, panels, predictions, checkpoints) is written to a
temporary file *in the same folder*, flushed and ``fsync``-ed, then renamed over the target
with ``os.replace`` (atomic on POSIX) and the folder is ``fsync``-ed. A temporary file in
``$TMPDIR`` would not do: when the target is on another filesystem (a bind mount, a network
disk) the "rename" becomes a copy that truncates the old file first, so an interruption leaves
neither the old nor the new content.

A failed write (a full disk, a read-only folder) raises :class:`WriteError`, which names the
target and says that the previous file, if any, is untouched; the partial temporary file is
removed.
"""

from __future__ import annotations

import contextlib
import errno as errno_mod
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO


class WriteError(OSError):
    """Writing a file failed; the message names the file, and the previous file is intact."""


def _describe(err: OSError, path: Path) -> str:
    if err.errno == errno_mod.ENOSPC:
        return (
            f"no space left on {path.parent} while writing {path.name} (free space or write "
            "elsewhere)"
        )
    return err.strerror or str(err)


def fsync_dir(folder: str | Path) -> None:
    """Flush a folder's entries (the rename) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | Path, tmp_path: str | Path | None = None) -> Iterator[IO[bytes]]:
    """Open a binary temporary file next to ``path``; on a clean exit it replaces ``path``.

    Args:
        path: the target.
        tmp_path: the temporary file (default: a unique ``.<name>.*.tmp`` in the same folder);
            it must be in the same folder as ``path``.

    Raises:
        WriteError: naming ``path``, when writing, syncing or renaming fails (the temporary
            file is removed; ``path`` keeps its previous content).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if tmp_path is None:
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            os.close(fd)  # reopened by name, so f.name says which file it is
        else:
            tmp = str(tmp_path)
        f = open(tmp, "wb")  # noqa: SIM115 - closed below, before the rename
    except OSError as err:
        raise WriteError(
            err.errno, f"cannot write {path}: {_describe(err, path)}", str(path)
        ) from err
    try:
        try:
            yield f
            f.flush()
            os.fsync(f.fileno())
        finally:
            f.close()
        os.replace(tmp, path)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            raise WriteError(
                err.errno,
                f"cannot write {path}: {_describe(err, path)}; the previous file (if any) is "
                "unchanged",
                str(path),
            ) from err
        raise
    fsync_dir(path.parent)


def _write_all(f: IO[bytes], data: bytes) -> None:
    """The one place bytes reach a file (tests replace it to simulate a full disk)."""
    f.write(data)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a synced temporary file in the same folder and a
    rename, so a reader never sees a half-written file and a crash keeps the old one."""
    with atomic_open(path) as f:
        _write_all(f, data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_with(path: str | Path, write: Callable[[IO[bytes]], None]) -> Path:
    """Stream into ``path`` with ``write(file)`` (e.g. ``torch.save``) under the same rules."""
    with atomic_open(path) as f:
        write(f)
    return Path(path)


__all__ = [
    "WriteError",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_with",
    "fsync_dir",
]
