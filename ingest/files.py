"""Input files: which files an input names, how they are opened, how their bytes become text.

Every reader of AIS files (NMEA logs in :mod:`ingest.nmea`, the file source of
:mod:`ingest.sources`, exports in :mod:`ingest.exports`, the batch inputs of
``deci backfill``) goes through this module, so the same folder gives the same
files to every command.

Listing (:func:`list_files`, :func:`expand_inputs`)
    A file named directly is read, whatever its name. A folder stands for its
    files, recursively, in name order (path parts compared one by one, so
    ``a/b`` comes before ``a-c``). Below the folder, a file is left out when any
    part of its path starts with ``.`` (``.hidden``, ``.git/x``, ``.cache/y.gz``):
    :func:`is_hidden` is that one rule. A glob (``*``, ``?``, ``[``) stands for
    its matches in name order (glob's own rule: ``*`` does not match a leading
    dot), each listed as above.
Decompression (:func:`open_binary`, :func:`iter_members`)
    By the last suffix, in any case: ``.gz``, ``.bz2`` and ``.xz`` are one
    compressed stream; ``.zip`` is every member that is not a folder and not
    hidden (the same rule, below the archive), in name order; anything else is
    read as it is. A file that cannot be opened, and a damaged archive, raise
    :class:`~ingest.errors.SourceError` naming the file (and the member); a
    stream that breaks while it is read raises one of :data:`READ_ERRORS`, which
    :func:`damaged` turns into that SourceError.
Text (:func:`text_lines`, :func:`decode_line`)
    Bytes are UTF-8. Bytes that are not become U+FFFD, never an exception: an
    NMEA line holding one fails its checks and is counted as a rejected line,
    a CSV value holding one fails its column's parse and the row is counted.
    ASCII is UTF-8, so a clean log reads the same either way. Where lines end
    is the reader's choice (NMEA logs: LF, CRLF or CR; sources: LF or CRLF;
    exports: the CSV reader's).
"""

from __future__ import annotations

import bz2
import contextlib
import glob
import gzip
import io
import lzma
import os
import zipfile
import zlib
from collections.abc import Callable, Generator, Iterator, Sequence
from pathlib import Path, PurePosixPath
from typing import IO, BinaryIO, cast

from ingest.errors import SourceError

HIDDEN_PREFIX = "."
"""A path part starting with this, below the folder (or archive) given, is hidden: its files are not read."""
COMPRESSED_SUFFIXES = (".gz", ".bz2", ".xz")
"""One compressed stream each, read transparently."""
ARCHIVE_SUFFIXES = (".zip",)
"""Archives: every member is read, in name order."""
ENCODING = "utf-8"
"""The text encoding of every input; bytes that are not UTF-8 become U+FFFD."""
READ_ERRORS: tuple[type[BaseException], ...] = (
    OSError, EOFError, zlib.error, lzma.LZMAError, zipfile.BadZipFile, NotImplementedError,
)
"""What a damaged file raises while it is read (NotImplementedError: a zip header naming an unknown method)."""
_GLOB_CHARS = "*?["


# ----------------------------------------------------------------------------- listing


def is_hidden(path: Path | PurePosixPath, root: Path | PurePosixPath | None = None) -> bool:
    """Whether any part of ``path`` below ``root`` (all of it without ``root``) starts with ``.``."""
    rel = path.relative_to(root) if root is not None else path
    return any(part.startswith(HIDDEN_PREFIX) and part not in (".", "..") for part in rel.parts)


def list_files(path: str | os.PathLike[str]) -> list[Path]:
    """The files ``path`` stands for: itself, or a folder's files (recursively, hidden ones left out) in name order.

    An empty folder gives an empty list; the caller says whether that is an error.

    Raises
    ------
    SourceError
        ``path`` does not exist.
    """
    p = Path(path)
    if p.is_dir():
        return sorted((f for f in p.rglob("*") if f.is_file() and not is_hidden(f, p)),
                      key=lambda f: f.relative_to(p).parts)
    if not p.exists():
        raise SourceError(f"input {p} not found: check the path (relative paths start from {Path.cwd()})",
                          details={"path": str(p)})
    return [p]


def expand_inputs(inputs: Sequence[str]) -> list[Path]:
    """Files, folders (their files in name order, hidden ones left out) and globs, in the order given.

    Raises
    ------
    SourceError
        A glob matches nothing, or a path does not exist.
    """
    out: list[Path] = []
    for item in inputs:
        matches = sorted(glob.glob(item)) if any(c in item for c in _GLOB_CHARS) else [item]
        if not matches:
            raise SourceError(f"{item}: no file matches this pattern", details={"path": item})
        for m in matches:
            p = Path(m)
            if not p.exists():
                raise SourceError(f"{m}: no such file or directory", details={"path": m})
            out.extend(list_files(p))
    return out


# ----------------------------------------------------------------------------- opening


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def is_compressed(path: Path) -> bool:
    """Whether ``path`` is read through a decompressor or an archive (by its suffix)."""
    return _suffix(path) in COMPRESSED_SUFFIXES + ARCHIVE_SUFFIXES


def _cannot_open(path: Path, exc: OSError) -> SourceError:
    details = {"path": str(path)}
    if isinstance(exc, FileNotFoundError):
        return SourceError(f"input file {path} not found: check the path (relative paths start from "
                           f"{Path.cwd()})", details=details)
    if isinstance(exc, PermissionError):
        return SourceError(f"input file {path} is not readable: fix its permissions (chmod a+r)", details=details)
    if isinstance(exc, IsADirectoryError):
        return SourceError(f"input {path} is a directory: give a file here", details=details)
    return SourceError(f"cannot open input file {path}: {exc.strerror or exc}", details=details)


def damaged(where: str, exc: BaseException) -> SourceError:
    """The SourceError for a file (or zip member, ``archive!member``) that broke while it was read."""
    return SourceError(f"cannot read {where}: {exc}; the file is damaged or not in the format its name says "
                       "(what was before the damage was read)", details={"path": where})


def open_binary(path: Path) -> BinaryIO:
    """One file's bytes, decompressing ``.gz``, ``.bz2`` and ``.xz`` (not ``.zip``: see :func:`iter_members`).

    Raises
    ------
    SourceError
        The file cannot be opened (missing, not readable, a folder).
    """
    suffix = _suffix(path)
    try:
        if suffix == ".gz":
            return cast(BinaryIO, gzip.open(path, "rb"))
        if suffix == ".bz2":
            return cast(BinaryIO, bz2.open(path, "rb"))
        if suffix == ".xz":
            return cast(BinaryIO, lzma.open(path, "rb"))
        return path.open("rb")
    except OSError as exc:
        raise _cannot_open(path, exc) from None


def iter_members(path: Path, *, accept: Callable[[str], bool] | None = None,
                 ) -> Generator[tuple[str, IO[bytes]], None, None]:
    """``(name, bytes)`` of each stream a file holds: the file itself, or each member of a ``.zip``.

    Parameters
    ----------
    path : Path
        The file.
    accept : callable, optional
        ``member name -> bool``: which zip members to read (default: every
        member that is not a folder and not hidden).

    Yields
    ------
    (str, binary stream)
        ``str(path)``, or ``"path!member"`` for a zip member. The stream is
        closed when the next one is asked for.

    Raises
    ------
    SourceError
        The file cannot be opened, or the archive (its directory, a member's
        header) is damaged. Damage inside a stream is raised while it is read
        (one of :data:`READ_ERRORS`): pass it to :func:`damaged`.
    """
    if _suffix(path) not in ARCHIVE_SUFFIXES:
        with open_binary(path) as stream:
            yield str(path), stream
        return
    try:
        archive = zipfile.ZipFile(path)
    except OSError as exc:
        raise _cannot_open(path, exc) from None
    except READ_ERRORS as exc:
        raise SourceError(f"cannot read {path}: {exc}; the archive is damaged", details={"path": str(path)}) from exc
    with archive:
        if any(not i.filename for i in archive.infolist()):  # zipfile cannot tell it from a folder, nor open it
            raise SourceError(f"cannot read {path}: a member has no name; the archive is damaged",
                              details={"path": str(path)})
        names = sorted(i.filename for i in archive.infolist() if not i.is_dir())
        for member in names:
            if not (accept(member) if accept is not None else not is_hidden(PurePosixPath(member))):
                continue
            where = f"{path}!{member}"
            try:
                member_stream = archive.open(member)
            except READ_ERRORS as exc:
                raise SourceError(f"cannot read {member!r} in {path}: {exc}; the archive is damaged",
                                  details={"path": where}) from exc
            with member_stream:
                yield where, member_stream


# ----------------------------------------------------------------------------- text


def text_lines(stream: IO[bytes]) -> io.TextIOWrapper:
    """A binary stream as text lines: UTF-8, bytes that are not as U+FFFD, LF, CRLF or CR ending a line."""
    return io.TextIOWrapper(cast(BinaryIO, stream), encoding=ENCODING, errors="replace", newline=None)


def decode_line(raw: bytes) -> tuple[str, bool]:
    """One line's bytes as text, and whether some were not UTF-8 (and became U+FFFD)."""
    try:
        return raw.decode(ENCODING), False
    except UnicodeDecodeError:
        return raw.decode(ENCODING, errors="replace"), True


def iter_text(path: Path) -> Iterator[str]:
    """The text lines (with their line ends) of a file, of every stream it holds (:func:`iter_members`).

    Raises
    ------
    SourceError
        The file cannot be opened or is damaged; the lines before the damage were yielded.
    """
    with contextlib.closing(iter_members(path)) as members:
        for where, stream in members:
            with text_lines(stream) as text:
                try:
                    yield from text
                except READ_ERRORS as exc:
                    raise damaged(where, exc) from exc


__all__ = [
    "ARCHIVE_SUFFIXES", "COMPRESSED_SUFFIXES", "ENCODING", "HIDDEN_PREFIX", "READ_ERRORS", "damaged",
    "decode_line", "expand_inputs", "is_compressed", "is_hidden", "iter_members", "iter_text", "list_files",
    "open_binary", "text_lines",
]
