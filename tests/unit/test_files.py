"""Which files each kind of input stands for, for every reader of files alike (ingest.files).

One table: each row writes files into a folder, names an input (a path, a
folder or a glob) and says, by hand, which files must be read and in which
order, or that the input is refused. Three readers read every row: NMEA logs
(:func:`ingest.nmea.iter_lines`), exports (:func:`ingest.exports.read_export`
of each listed file) and the file source of ``deci ingest``
(:class:`ingest.sources.FileSource`); and :func:`ingest.files.expand_inputs`
(``deci backfill``) must list exactly the files they read.

Each written file is tagged: an NMEA log's lines are ``TAG-1`` and ``TAG-2``,
an export's one row has the MMSI ``MMSI_OF[TAG]``; what a reader gives back is
turned back into tags and compared with the row's expectation.
"""

from __future__ import annotations

import bz2
import gzip
import io
import lzma
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from ingest import files
from ingest.errors import SourceError
from ingest.exports import iter_export, read_export
from ingest.nmea import NmeaDecoder, iter_lines
from ingest.sources import FileSource, open_source

TAGS = ("a", "b", "c", "d", "e", "m1", "m2", "h", "x1", "x2", "y", "z")
MMSI_OF = {tag: 211_000_001 + i for i, tag in enumerate(TAGS)}
TAG_OF = {mmsi: tag for tag, mmsi in MMSI_OF.items()}
HEADER = "timestamp,mmsi,lat,lon,sog,cog,heading\n"


def nmea_text(tag: str) -> bytes:
    return f"{tag}-1\n{tag}-2\n".encode()


def export_text(tag: str) -> bytes:
    return (HEADER + f"2024-01-01T00:00:00Z,{MMSI_OF[tag]},43.5,10.2,5.0,90.0,91\n").encode()


def compress(name: str, data: bytes) -> bytes:
    """``data`` as the content of a file called ``name`` (compressed as its suffix says)."""
    name = name.lower()
    if name.endswith(".gz"):
        return gzip.compress(data, mtime=0)
    if name.endswith(".bz2"):
        return bz2.compress(data)
    if name.endswith(".xz"):
        return lzma.compress(data)
    return data


def zipped(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def damaged_gz(data: bytes) -> bytes:
    whole = gzip.compress(data * 2000, mtime=0)
    return whole[: len(whole) // 2]


def damaged_zip(data: bytes) -> bytes:
    whole = bytearray(zipped({"a.csv": data * 2000}))
    middle = len(whole) // 3
    whole[middle : middle + 64] = bytes(64)   # the member's deflate stream, not the central directory
    return bytes(whole)


@dataclass(frozen=True)
class Case:
    """One kind of input: what is written, what is named, what must be read."""

    id: str
    files: dict[str, str | tuple[str, ...] | Callable[[bytes], bytes] | None]
    """Relative path -> tag, zip member tags (``"name:tag"``), a damaging writer of tag ``a``, or None (a folder)."""
    given: str
    read: tuple[str, ...] | str
    """Tags read in this order, or ``"refused"`` (a SourceError), or ``"damaged"``."""
    source: tuple[str, ...] | str | None = None
    """What the file source gives when it differs from ``read``."""
    nmea_only: bool = field(default=False)


CASES = [
    Case("plain", {"a.log": "a"}, "a.log", ("a",)),
    Case("gz", {"a.log.gz": "a"}, "a.log.gz", ("a",)),
    Case("bz2", {"a.log.bz2": "a"}, "a.log.bz2", ("a",)),
    Case("xz", {"a.log.XZ": "a"}, "a.log.XZ", ("a",)),
    Case("zip, every member in name order, hidden ones left out",
         {"a.zip": ("m2.csv:m2", "m1.csv:m1", ".m3.csv:h", "__MACOSX/._m1.csv:h", "sub/:")}, "a.zip", ("m1", "m2")),
    Case("hidden file named directly", {".a.log": "a"}, ".a.log", ("a",)),
    Case("hidden file in a folder", {"d/b.log": "b", "d/.a.log": "a"}, "d", ("b",)),
    Case("file in a hidden folder", {"d/b.log": "b", "d/.cache/a.log": "a", "d/c/.git/h.log": "h"}, "d", ("b",)),
    Case("hidden folder named as the root", {".d/b.log": "b", ".d/c.log.gz": "c"}, ".d", ("b", "c")),
    Case("folder, recursively, path parts in name order",
         {"d/b.log": "b", "d/a/c.log.gz": "c", "d/a-z.log": "z", "d/a/e/d.log.bz2": "d"}, "d", ("c", "d", "z", "b")),
    Case("glob", {"d/x1.log": "x1", "d/x2.log.bz2": "x2", "d/y.log": "y", "d/.x3.log": "h"}, "d/x*", ("x1", "x2")),
    Case("glob matching a folder", {"d/x1/b.log": "b", "d/x1/.h.log": "h", "d/x2.log": "x2"}, "d/x*", ("b", "x2")),
    Case("empty folder", {"d": None}, "d", (), source="refused"),
    Case("missing path", {}, "nope.log", "refused"),
    Case("glob matching nothing", {"d/a.log": "a"}, "d/*.gz", "refused"),
    Case("damaged gz", {"a.log.gz": damaged_gz}, "a.log.gz", "damaged"),
    Case("damaged zip member", {"a.zip": damaged_zip}, "a.zip", "damaged"),
    Case("not a zip at all", {"a.zip": lambda data: data}, "a.zip", "damaged"),
]


def write(root: Path, case: Case, content: Callable[[str], bytes]) -> None:
    for rel, what in case.files.items():
        path = root / rel
        if what is None:
            path.mkdir(parents=True)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(what, tuple):
            members = {}
            for item in what:
                name, _, tag = item.partition(":")
                members[name] = content(tag) if tag else b""
            data = zipped(members)
        elif callable(what):
            data = what(content("a"))
        else:
            data = compress(rel, content(what))
        path.write_bytes(data)


def tags_of_lines(lines: list[str]) -> tuple[str, ...]:
    """The tags of ``TAG-1``/``TAG-2`` line pairs, checking that each file gave both lines."""
    stripped = [line.rstrip("\r\n") for line in lines]
    tags = tuple(line[:-2] for line in stripped[::2])
    assert stripped == [f"{t}-{k}" for t in tags for k in (1, 2)]
    return tags


def nmea_read(given: str) -> tuple[str, ...]:
    if any(c in given for c in "*?["):
        return tags_of_lines([line for p in files.expand_inputs([given]) for line in iter_lines(p)])
    return tags_of_lines(list(iter_lines(given)))


def source_read(given: str) -> tuple[str, ...]:
    listed = files.expand_inputs([given]) if any(c in given for c in "*?[") else [Path(given)]
    lines: list[str] = []
    for p in listed:
        with FileSource(p) as source:
            lines += [line for line, _ in source]
            if source.counters.read_errors:
                raise SourceError(f"{source.counters.read_errors} read errors")
    return tags_of_lines(lines)


def export_read(given: str) -> tuple[str, ...]:
    out: list[str] = []
    for p in files.expand_inputs([given]):
        got = read_export(p)
        out += [TAG_OF[int(m)] for m in got.positions["mmsi"]]
    return tuple(out)


READERS = {
    "nmea": (nmea_text, nmea_read),
    "export": (export_text, export_read),
    "source": (nmea_text, source_read),
}


@pytest.mark.parametrize("reader", list(READERS))
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_which_files_an_input_stands_for(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, case: Case,
                                         reader: str) -> None:
    content, read = READERS[reader]
    write(tmp_path, case, content)
    monkeypatch.chdir(tmp_path)
    expected = case.source if reader == "source" and case.source is not None else case.read
    if isinstance(expected, str):
        with pytest.raises(SourceError) as info:
            read(case.given)
        assert str(info.value).strip()
        return
    assert read(case.given) == expected
    # deci backfill's listing holds exactly the files the reader read, in the same order
    listed = files.expand_inputs([case.given])
    assert tuple(tag for p in listed for tag in read(str(p))) == expected


def test_the_listing_is_the_same_for_backfill_and_ingest(tmp_path: Path) -> None:
    for rel in ("b.log", "a/c.log.gz", "a-z.log", ".h.log", ".git/x.log", "a/.cache/y.log", "a/e/d.log"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x\n")
    by_hand = [tmp_path / r for r in ("a/c.log.gz", "a/e/d.log", "a-z.log", "b.log")]
    assert files.expand_inputs([str(tmp_path)]) == by_hand
    assert FileSource(tmp_path).files == by_hand
    assert open_source(f"file:{tmp_path}").files == by_hand  # type: ignore[attr-defined]


def test_a_damaged_archive_keeps_what_was_before_the_damage(tmp_path: Path) -> None:
    data = b"".join(f"line-{i}\n".encode() for i in range(200_000))
    whole = gzip.compress(data, mtime=0)
    path = tmp_path / "cut.log.gz"
    path.write_bytes(whole[: len(whole) // 2])
    lines: list[str] = []
    with pytest.raises(SourceError, match="cut.log.gz"):
        for line in iter_lines(path):
            lines.append(line)
    assert 0 < len(lines) < 200_000
    assert lines == [f"line-{i}\n" for i in range(len(lines))]   # nothing garbled before the damage
    with FileSource(path) as source:
        got = [line for line, _ in source]
        assert source.counters.read_errors == 1
    assert 0 < len(got) < 200_000
    assert got == [f"line-{i}" for i in range(len(got))]


def with_checksum(body: str) -> str:
    sum_ = 0
    for ch in body.encode("ascii"):
        sum_ ^= ch
    return f"!{body}*{sum_:02X}"


def test_bytes_that_are_not_utf8_are_counted_not_raised(tmp_path: Path) -> None:
    good = with_checksum("AIVDM,1,1,,A,139Lg1hP1s0fdB0Nu<p1j1H1P000,0")
    bad_byte = good.encode()[:20] + b"\xff" + good.encode()[21:]
    latin1 = good.replace("139L", "13é9L").encode("latin-1")
    path = tmp_path / "mixed.nmea.xz"
    path.write_bytes(lzma.compress(b"\n".join([good.encode(), bad_byte, latin1, good.encode()]) + b"\n"))
    lines = list(iter_lines(path))
    assert [line.rstrip("\n") for line in lines] == [
        good, good[:20] + "\ufffd" + good[21:], good.replace("139L", "13\ufffd9L"), good]
    decoder = NmeaDecoder()
    for line in lines:
        decoder.feed(line)
    decoder.finish()
    assert decoder.stats.lines == 4
    # the two lines with a replaced byte are rejected as sentences; the good ones decode (and wait for a time)
    assert decoder.stats.messages == 2
    assert decoder.stats.rejected.get("malformed_sentence") == 2
    with FileSource(path) as source:
        assert len(list(source)) == 4
        assert source.counters.decode_errors == 2
    assert files.decode_line(b"caf\xc3\xa9 \xff") == ("café \ufffd", True)
    assert files.decode_line(b"plain") == ("plain", False)


def test_an_export_with_a_bad_byte_counts_the_row(tmp_path: Path) -> None:
    rows = [f"2024-01-01T00:0{i}:00Z,{MMSI_OF['a']},43.5,10.2,5.0,90.0,91\n" for i in range(3)]
    body = (HEADER + rows[0] + rows[1].replace("43.5", "4\udcff3.5") + rows[2]).encode("utf-8", "surrogateescape")
    path = tmp_path / "e.csv.gz"
    path.write_bytes(gzip.compress(body, mtime=0))
    got = read_export(path)
    assert (got.rows, len(got.positions), got.rejected) == (3, 2, 1)
    assert sum(r.rows for r in iter_export(path)) == 3


def test_a_zip_export_without_a_csv_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "notes.zip"
    path.write_bytes(zipped({"readme.md": b"no data\n", ".hidden.csv": export_text("a")}))
    with pytest.raises(SourceError, match="holds no .csv file"):
        read_export(path)
