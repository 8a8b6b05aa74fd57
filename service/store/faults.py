"""Storage faults as one error: what broke, where, and how to fix it.

Writes and reads of the store fail in a few ways that an operator can fix:
the disk is full, the data folder is read-only or not writable by the
service's user, the SQLite database is locked by another connection for
longer than ``store.busy_timeout_s``, the disk reports I/O errors, a
PostgreSQL server cannot be reached, or a file is corrupt. :func:`guard`
turns the exceptions of the OS, SQLAlchemy and pyarrow into one
:class:`~ingest.errors.StoreError` whose ``kind`` names the fault and whose
message says what to do; the live worker keeps its closed minutes and
retries, ``deci backfill`` exits with the message.

:func:`check_folders` is the API's own look at the data folder (``/readyz``):
the heartbeat files of a worker live in that folder, so when it is read-only
or full the worker's report cannot reach the API, and the API looks itself.

>>> try:
...     with guard("writing minutes", "var/parquet"):
...         raise OSError(28, "No space left on device", "var/parquet/x.tmp")
... except StoreError as exc:
...     print(exc.kind)
disk_full
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import make_url

from ingest.errors import DeciError, StoreError

__all__ = ["TRANSIENT", "StoreError", "check_folders", "check_store_folders", "classify", "guard", "store_folders"]

TRANSIENT = frozenset({"locked", "unreachable", "io_error"})
"""Faults that often clear by themselves (reported degraded first, down after ``store.down_after_s``)."""

_ERRNO_KINDS = {
    errno.ENOSPC: "disk_full",
    errno.EDQUOT: "disk_full",
    errno.EFBIG: "disk_full",
    errno.EROFS: "read_only",
    errno.EACCES: "permission",
    errno.EPERM: "permission",
    errno.EIO: "io_error",
    errno.ENOENT: "missing",
}

_TEXT_KINDS = (  # (pattern in the message, kind): pyarrow and the database drivers lose errno
    (re.compile(r"no space left|disk is full|disk quota|file too large", re.I), "disk_full"),
    (re.compile(r"read-only file system|readonly database|read-only database", re.I), "read_only"),
    (re.compile(r"permission denied|operation not permitted", re.I), "permission"),
    (re.compile(r"database is locked|database table is locked|lock timeout|could not obtain lock", re.I), "locked"),
    (re.compile(r"disk i/o error|input/output error", re.I), "io_error"),
    (re.compile(r"malformed|file is not a database|file is encrypted", re.I), "corrupt_database"),
    (re.compile(r"connection refused|could not connect|connection failed|server closed the connection|"
                r"terminating connection|unable to open database file|timeout expired|no route to host|"
                r"name or service not known", re.I), "unreachable"),
)

_ERRNO_IN_TEXT = re.compile(r"\[Errno (\d+)\]")

_FIXES = {
    "disk_full": "free space on the disk that holds it (or move store.data_dir / the database to a larger one)",
    "read_only": "remount the file system read-write, or set store.data_dir to a writable folder",
    "permission": "give the service's user write access to it (chown/chmod store.data_dir and the database file)",
    "locked": "another connection holds the database's write lock for longer than store.busy_timeout_s: "
              "end that process's long transaction (a backup, a sqlite3 shell in BEGIN)",
    "io_error": "the disk reports I/O errors: check it (dmesg, SMART) and the free space",
    "unreachable": "start the database server or fix store.database_url (host, port, credentials, file path)",
    "missing": "a folder of the store is gone (unmounted or deleted): mount it again or recreate store.data_dir",
    "corrupt_database": "the database file is damaged: restore it from a backup, or point store.database_url "
                        "at a new file and rerun deci backfill",
    "error": "check the disk and the database; the worker retries",
}


def fix_for(kind: str) -> str:
    """How to fix a fault of ``kind`` (one sentence)."""
    return _FIXES.get(kind, _FIXES["error"])


def kind_of(exc: BaseException) -> str:
    """The fault kind of an OS, driver or pyarrow exception (``error`` when unknown)."""
    for e in _chain(exc):
        code = getattr(e, "errno", None)
        if isinstance(code, int) and code in _ERRNO_KINDS:
            return _ERRNO_KINDS[code]
    text = " ".join(str(e) for e in _chain(exc))
    found = _ERRNO_IN_TEXT.search(text)
    if found and int(found.group(1)) in _ERRNO_KINDS:
        return _ERRNO_KINDS[int(found.group(1))]
    for pattern, kind in _TEXT_KINDS:
        if pattern.search(text):
            return kind
    return "error"


def classify(exc: BaseException, *, what: str, where: str) -> StoreError:
    """A :class:`StoreError` for ``exc`` raised while doing ``what`` on ``where`` (a path or URL)."""
    kind = kind_of(exc)
    names = (getattr(e, "filename", None) for e in _chain(exc))
    filename = next((n for n in names if n), None)
    target = os.fspath(filename) if filename is not None else where
    first = (str(getattr(exc, "orig", None) or exc).splitlines() or [""])[0][:300]
    return StoreError(
        f"{what} failed: {kind.replace('_', ' ')} at {target} ({first}); {fix_for(kind)}",
        kind=kind, details={"where": str(target), "error": f"{type(exc).__name__}: {first}"},
    )


_DB_FAULTS = (sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.InternalError, sa_exc.TimeoutError)


def is_fault(exc: BaseException) -> bool:
    """True for exceptions of the disk or the database (not of bad input or a bug)."""
    if isinstance(exc, DeciError):
        return False
    if isinstance(exc, (OSError, *_DB_FAULTS)):  # pyarrow's I/O errors are OSErrors
        return True
    # sqlite3's "database disk image is malformed" is a plain DatabaseError
    return type(exc) is sa_exc.DatabaseError


@contextlib.contextmanager
def guard(what: str, where: str | os.PathLike[str]) -> Iterator[None]:
    """Re-raise storage faults inside the block as :class:`StoreError` (other errors pass)."""
    try:
        yield
    except StoreError:
        raise
    except Exception as exc:
        if not is_fault(exc):
            raise
        raise classify(exc, what=what, where=os.fspath(where)) from exc


def check_folders(folders: list[Path], *, min_free_bytes: int = 0) -> list[dict[str, str]]:
    """Faults of the folders the store writes to, as ``{"kind", "where", "message"}`` dicts.

    A folder that does not exist yet is skipped (the store creates it). Looked at: a read-only
    file system (``statvfs`` flag), write permission for this process (``os.access``), and free
    space at or under ``min_free_bytes``. Cheap enough for every ``/readyz``.
    """
    out: list[dict[str, str]] = []
    for folder in folders:
        try:
            vfs = os.statvfs(folder)
        except FileNotFoundError:
            continue
        except OSError as exc:
            kind = kind_of(exc)
            out.append({"kind": kind, "where": str(folder),
                        "message": f"{folder}: cannot look at it ({exc}); {fix_for(kind)}"})
            continue
        free = vfs.f_bavail * vfs.f_frsize
        if vfs.f_flag & os.ST_RDONLY:
            kind, why = "read_only", "is on a read-only file system"
        elif not os.access(folder, os.W_OK | os.X_OK):
            kind, why = "permission", "is not writable by this process"
        elif free <= min_free_bytes:
            kind, why = "disk_full", f"has {free / 2**20:.1f} MiB free (store.min_free_mb = {min_free_bytes / 2**20:g})"
        else:
            continue
        out.append({"kind": kind, "where": str(folder), "message": f"{folder} {why}; {fix_for(kind)}"})
    return out


def store_folders(settings: Any) -> list[Path]:
    """The folders the store writes to: the Parquet dataset and a SQLite file's folder."""
    folders = [Path(settings.parquet_dir)]
    url = make_url(settings.store.database_url)
    if url.get_backend_name() == "sqlite" and url.database:
        db_dir = Path(url.database).resolve().parent
        if db_dir not in folders:
            folders.append(db_dir)
    return folders


def check_store_folders(settings: Any, folders: list[Path] | None = None) -> list[dict[str, str]]:
    """:func:`check_folders` of :func:`store_folders` (or ``folders``, when the caller keeps them) with
    ``store.min_free_mb`` (none when ``store.check_data_dir`` is false)."""
    if not settings.store.check_data_dir:
        return []
    return check_folders(store_folders(settings) if folders is None else folders,
                         min_free_bytes=int(settings.store.min_free_mb * 2**20))


def _chain(exc: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        yield cur
        orig = getattr(cur, "orig", None)
        if isinstance(orig, BaseException) and id(orig) not in seen:
            yield orig
            seen.add(id(orig))
        cur = cur.__cause__ or cur.__context__
