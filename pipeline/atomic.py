"""The one way facestim puts a file on disk: write a hidden temporary file beside the target,
then ``os.replace`` it over the target (atomic on POSIX), so a reader never sees a half-written
file and a crash, a SIGKILL or a full disk leaves the previous file (or nothing) in place.

* :func:`atomic_write` writes one file;
* :class:`Staging` is a batch: every file is written to its temporary name first and all of them
  are moved into place together by :meth:`Staging.commit`, so a stage that fails half way over 60
  subjects leaves every previous layer as it was (the one staging scheme of the package).

Temporary files are named ``.<name>.<pid>.<token>.tmp<suffix>`` beside their target (same folder,
so ``os.replace`` never crosses file systems, and same suffix, so USD picks the same format and a
layer's relative asset paths resolve as they will after the move). A process killed mid-write
leaves such a file behind; :func:`remove_stale_temps` deletes those whose process is gone.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import secrets
from pathlib import Path
from typing import Callable

from pipeline.errors import WriteError

log = logging.getLogger(__name__)

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp(?P<suffix>\.[^.]*)?$")
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def temp_path(target: str | os.PathLike) -> Path:
    """A fresh hidden name beside ``target`` with the same suffix (nothing is created)."""
    target = Path(target)
    return target.with_name(f".{target.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{target.suffix}")


def is_temp(path: str | os.PathLike) -> bool:
    """True for a name made by :func:`temp_path`."""
    return _TEMP.match(Path(path).name) is not None


def write_error(exc: OSError, target: str | os.PathLike) -> WriteError:
    """The one-line error for an OSError raised while writing ``target``."""
    if exc.errno in _NO_SPACE:
        return WriteError("no space left on the device; nothing was changed (free some space and rerun)", target)
    reason = exc.strerror or (str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    return WriteError(f"cannot write the file: {reason}", target)


def _write_temp(target: Path, write: Callable[[Path], None]) -> Path:
    """Run ``write(tmp)`` for a fresh temporary name beside ``target``; returns the temporary path.
    On any exception the temporary file is removed; OSError becomes a one-line WriteError."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(target)
    try:
        write(tmp)
        if not tmp.is_file():
            raise WriteError("the writer produced no file", target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_error(exc, target) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def atomic_write(target: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Write ``target`` atomically: ``write(tmp)`` must create the file ``tmp``; it is then moved
    over ``target``. Returns ``target``. Raises WriteError (one line) when the disk is full or
    the file cannot be written; ``target`` is then untouched."""
    target = Path(target)
    tmp = _write_temp(target, write)
    try:
        os.replace(tmp, target)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_error(exc, target) from exc
    return target


def atomic_write_bytes(target: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``target`` atomically (see :func:`atomic_write`)."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())

    return atomic_write(target, write)


class Staging:
    """A batch of files that land together.

    >>> with Staging() as batch:            # doctest: +SKIP
    ...     batch.write(a, write_a)          # written to a temporary name beside ``a``
    ...     batch.write(b, write_b)
    ... # on leaving the block without an exception both are moved into place; on an exception
    ... # neither is, their temporary files are removed, and folders the batch created are removed
    ... # again when empty.
    """

    def __init__(self):
        self._pending: list[tuple[Path, Path]] = []  # (temporary, target)
        self._made: list[Path] = []

    def write(self, target: str | os.PathLike, write: Callable[[Path], None]) -> Path:
        """Stage ``target``: ``write(tmp)`` creates its content now; the move waits for commit."""
        target = Path(target)
        missing = [p for p in [target.parent, *target.parent.parents] if not p.exists()]
        self._made.extend(reversed(missing))
        tmp = _write_temp(target, write)
        self._pending.append((tmp, target))
        return target

    @property
    def targets(self) -> list[Path]:
        return [target for _, target in self._pending]

    def commit(self) -> list[Path]:
        """Move every staged file into place (in staging order); returns the targets."""
        done = []
        for tmp, target in self._pending:
            try:
                os.replace(tmp, target)
            except OSError as exc:
                self.abort()
                raise write_error(exc, target) from exc
            done.append(target)
        self._pending.clear()
        self._made.clear()
        return done

    def abort(self) -> None:
        """Drop every staged file and the folders this batch created (when empty)."""
        for tmp, _ in self._pending:
            tmp.unlink(missing_ok=True)
        self._pending.clear()
        for folder in reversed(self._made):
            try:
                folder.rmdir()
            except OSError:
                pass
        self._made.clear()

    def __enter__(self) -> "Staging":
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.commit()
        else:
            self.abort()


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder: str | os.PathLike, recursive: bool = True) -> list[Path]:
    """Delete temporary files under ``folder`` left by processes that no longer run (a stage
    killed mid-write); returns what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for path in folder.rglob(".*.tmp*") if recursive else folder.glob(".*.tmp*"):
        match = _TEMP.match(path.name)
        if match and path.is_file() and not _alive(int(match["pid"])):
            path.unlink(missing_ok=True)
            removed.append(path)
            log.info("removed %s, left by an interrupted run", path)
    return removed
