"""NMEA 0183 AIVDM/AIVDO lines to position and static records (docs/method.md §5–6).

Framing, time and validation are ours; the bits are pyais's. Two decoders
(``decoder=``, the ``ingest.decoder`` setting, ``deci decode --decoder``) give
the same records, counts and rejects:

* ``"pyais"``, the reference: every payload is decoded with
  ``pyais.messages.MSG_CLASS[type].from_vector`` (the same decoder
  ``pyais.decode`` ends in), message by message;
* ``"fast"`` (the default): complete messages are collected (up to
  :data:`FAST_BATCH`, and before any output is taken) and the types the index
  uses are bit-sliced as columns by :mod:`ingest.fastdecode` with pyais's
  scaling; every other type, payloads shorter than their type's layout and
  type 24 parts of other layouts still go to pyais, one by one, in the same
  batch. Validation (:func:`ingest.records.check_position`) runs on the
  columns. Rejects of a batch reach the rejects file when the batch is
  decoded (in message order, after the framing rejects of the lines read
  meanwhile), each in the minute it would have had.

:meth:`NmeaDecoder.feed_lines` takes a batch of lines with the results of
:meth:`NmeaDecoder.feed` on each: the checksums of an all-ASCII batch come from
one prefix XOR of its bytes, and with the fast decoder the common lines (a
single-fragment sentence behind a tag block time or a leading epoch) are found
and cut into fields with array operations on the batch's bytes (delimiter
positions, the tag blocks' times parsed once per distinct block, epochs read
exactly as ``float`` reads them); only their duplicate memo and queue steps
stay per line, and their payloads reach :mod:`ingest.fastdecode` as offsets
into the batch's bytes. Every other line takes the per-line framing in its
place. ``decode_paths``, backfill, ``deci decode`` and the live worker feed
batches.

One line, in order:

1. blank lines are skipped and not counted (they carry nothing; ``lines``
   counts only the others);
2. a leading epoch (``1452468552.938 !AIVDM,...``, seconds or milliseconds
   by magnitude, see :func:`epoch_to_ms`);
3. an NMEA 4 tag block (``\\s:src,c:1234567890*hh\\``): its checksum must
   hold and every field be ``key:value`` (else ``bad_tag_block``); ``c:`` is
   the time, ``s:`` the source station; grouping fields (``g:``, ``1G2:``) are
   accepted and not used, reassembly goes by the sentence's own fields; a tag
   block with no sentence after it is a ``malformed_sentence``;
4. the sentence: ``$PGHP,1,...`` (Gatehouse) gives the time of the next AIS
   sentence (a multipart message takes its first fragment's time); ``!xxVDM``
   / ``!xxVDO`` with any talker (``AI``, ``AB``, ``BS``, ``SA``, ``--``, ...)
   is AIS; everything else (GPS sentences, ``$PFOO``, comments, text) is
   ``not_ais``. The checksum covers the characters between the delimiter and
   ``*``; whatever follows its two hex digits (USCG/AISHub fields such as
   ``,s1234,d-100,T12.3,1357134218``, or the literal text ``\\x0d\\x0a``) is
   ignored.

The time of a report is, in this order, the tag block's ``c:``, the leading
epoch, the last ``$PGHP`` line (used once), the trailing USCG/AISHub unix
time (only with ``trailing_epoch=True``: docs/method.md §6 does not list it, and
in the USCG format it is the logger's receive time, often on a different
clock from the station's; off by default), the receive time a live source
passes to :meth:`NmeaDecoder.feed`, else none.

Multipart messages are reassembled per (talker, channel, sequence id) within
one decoder (the tag block's ``s:`` is left out of the key: feeds often put it
on the first fragment only): fragments must come in order (1, 2, ...); a fragment that does not continue
its key's pending message, the pending message it interrupts, and pending
messages older than ``fragment_expiry_s`` of feed time (or still pending at
:meth:`NmeaDecoder.finish`) are ``orphan_fragment`` rejects, one per
fragment. Feed time is the latest report time seen; input without any time
cannot expire fragments by time: they wait for a fragment 1 on the same key or
the end of input. Satellite feeds whose times jump by minutes between
fragments need a larger ``fragment_expiry_s``.

Message types come from pyais (types 28-63 have no decoder there: they are
``decode_error``; type 0, which pyais reads as a type 1 layout, is ignored as
type 0). An empty payload is a ``malformed_sentence``.

Duplicates (docs/method.md §5): the same payload (hence the same MMSI) within
``dedup_window_s`` of its first reception is one report, at the first
reception's time; talker and channel do not matter. Messages without a time
are never deduplicated (there is no window to compare against).

Classes: ``A`` for types 1, 2, 3, 5 and 27 (27 is the long-range broadcast of
Class A and Class B "SO" sets; it carries no class bit, and 27 reports are
taken as A, whose nominal intervals docs/method.md §5 then applies), ``B`` for 18,
19 and 24. Type 27 sends SOG in whole knots (63 = not available) and COG in
whole degrees (511 = not available); both are mapped to NaN before
:func:`ingest.records.check_position`.

Static records: ``length_m = to_bow + to_stern``, NaN when that is 0 or a
part is not sent; ``ship_type`` 0 ("not available") is NaN; an empty name is
``None`` (pyais strips the trailing ``@`` padding). ``ship_type`` is the code
as sent (pyais's enum folds reserved codes such as 38 into others). Type 24 parts A (name) and B (type, dimensions) are merged per
MMSI: each part gives a static record with what is known so far.
"""

from __future__ import annotations

import bisect
import calendar
import itertools
import json
import logging
import math
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import reduce
from operator import xor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pyais.bit_vector import bit_vector
from pyais.messages import MSG_CLASS, MessageType5, MessageType19, MessageType24PartB

from ingest import files
from ingest.counts import MinuteCounts
from ingest.errors import InputError
from ingest.fastdecode import FastFields, slice_batch, slice_flat
from ingest.fastdecode import compiled as _compiled
from ingest.fastdecode import names as six_bit_names
from ingest.records import (
    COG_NOT_AVAILABLE,
    HEADING_NOT_AVAILABLE,
    LAT_NOT_AVAILABLE,
    LON_NOT_AVAILABLE,
    MAX_TIME_MS,
    MMSI_MAX,
    MMSI_MIN,
    SOG_NOT_AVAILABLE,
    Reason,
    RejectCounter,
    check_position,
)
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS
from ingest.units import MINUTE_MS

log = logging.getLogger("deci.nmea")

__all__ = [
    "DecodeResult",
    "DecodeStats",
    "NmeaDecoder",
    "batches",
    "decode_paths",
    "epoch_to_ms",
    "iter_lines",
    "line_time_ms",
    "record_to_json",
]

EPOCH_MS_THRESHOLD = 100_000_000_000
"""An epoch at or above this is in milliseconds (1e11 s is the year 5138; 1e11 ms is 1973)."""


POSITION_TYPES = frozenset({1, 2, 3, 18, 19, 27})
STATIC_TYPES = frozenset({5, 19, 24})
CLASS_OF_TYPE = {1: "A", 2: "A", 3: "A", 5: "A", 27: "A", 18: "B", 19: "B", 24: "B"}
MAX_FRAGMENTS = 9
TYPE27_SOG_NOT_AVAILABLE = 63
TYPE27_COG_NOT_AVAILABLE = 511


def _field_position(cls: Any, name: str) -> tuple[int, int]:
    """(offset, width) of a field in pyais's declared layout of a message class."""
    for entry in cls.decoder_plan():
        if entry[0] == name:
            return int(entry[1]), int(entry[2])
    raise LookupError(f"pyais {cls.__name__} has no field {name!r}")


# pyais turns ship_type into its ShipType enum, which maps reserved codes (for
# example 38 or 107) to a neighbouring member or to 0; we keep the code as sent,
# read with pyais's bit vector at the offset pyais declares for the field.
SHIP_TYPE_FIELD = {
    5: _field_position(MessageType5, "ship_type"),
    19: _field_position(MessageType19, "ship_type"),
    24: _field_position(MessageType24PartB, "ship_type"),
}

_HEX = {f"{i:02X}": i for i in range(256)} | {f"{i:02x}": i for i in range(256)}
_TAG_CACHE: dict[str, tuple[bool, int | None, str | None]] = {}
_TAG_CACHE_SIZE = 4096  # tag blocks repeat within a second on busy feeds
# message type of a payload's first character, as pyais's bit vector reads it
_TYPE_OF_FIRST = {
    chr(c): bit_vector(bytes([c]), 0).get(0, 6) for c in [*range(48, 88), *range(96, 120)]
}
_SMALL = {str(i): i for i in range(10)}
DECODERS = ("fast", "pyais")
"""The values of ``NmeaDecoder(decoder=...)`` and of the ``ingest.decoder`` setting."""
FAST_BATCH = 4096
"""Complete messages the fast path collects before slicing them (outputs flush earlier)."""
_NOT_SEEN_MS = -(1 << 62)  # the memo's time of a payload it does not hold (out of any window)
_MAX_GENERATIONS = 64  # memo generations in one run scanned with arrays; past them, message by message
_FEW_MESSAGES = 16  # fewer messages (left, or in a generation) than this go message by message
_PAIR_KEY_MAX_CHARS = 12  # ",seq,channel" of a two-part message compared as bytes (longer: left to _feed)
_VDM = frozenset({"VDM", "VDO"})
_FILL = {str(i): i for i in range(6)}
_NAN = math.nan

MINUTE_STATS_COLUMNS = {
    "minute_ms": "int64",
    "messages": "int64",
    "positions": "int64",
    "statics": "int64",
    "duplicates": "int64",
    "rejected": "int64",
    "rejects_json": "object",
}


def epoch_to_ms(value: float) -> int:
    """Unix time in seconds or milliseconds (chosen by magnitude) to integer milliseconds.

    Parameters
    ----------
    value : float
        Seconds (with any fraction) when below :data:`EPOCH_MS_THRESHOLD`,
        else milliseconds.

    Returns
    -------
    int
        Unix milliseconds, rounded to the nearest millisecond.

    Examples
    --------
    >>> epoch_to_ms(1452468552.938), epoch_to_ms(1354719387000)
    (1452468552938, 1354719387000)
    """
    if value >= EPOCH_MS_THRESHOLD:
        return int(round(value))
    return int(round(value * 1000.0))


def _parse_tag_block(text: str) -> tuple[bool, int | None, str | None]:
    """``(ok, c_ms, source)`` of the inside of a tag block (between the backslashes)."""
    star = text.rfind("*")
    if star < 0:
        return False, None, None
    want = _HEX.get(text[star + 1 :])
    body = text[:star]
    try:
        raw = body.encode("ascii")
    except UnicodeEncodeError:
        return False, None, None
    if want is None or reduce(xor, raw, 0) != want or not body:
        return False, None, None
    c_ms: int | None = None
    source: str | None = None
    for item in body.split(","):
        key, sep, value = item.partition(":")
        if not sep or not key or not value:
            return False, None, None
        if key == "c":
            try:
                number = float(value)
            except ValueError:
                return False, None, None
            if not math.isfinite(number) or number < 0:
                return False, None, None
            c_ms = epoch_to_ms(number)
            if c_ms > MAX_TIME_MS:
                return False, None, None
        elif key == "s":
            source = value
    return True, c_ms, source


def _split_epoch(s: str) -> tuple[int | None, str]:
    """``(time_ms, rest)`` of a line starting with a digit; ``time_ms`` None when it is not an epoch."""
    parts = s.split(None, 1)
    if len(parts) != 2:
        return None, s
    try:
        number = float(parts[0])
    except ValueError:
        return None, s
    if not math.isfinite(number) or number < 0:
        return None, s
    time_ms = epoch_to_ms(number)
    if time_ms > MAX_TIME_MS:
        return None, s
    return time_ms, parts[1]


def line_time_ms(line: str) -> int | None:
    """The time a single line carries itself: its tag block ``c:``, else its leading epoch.

    ``$PGHP`` lines, trailing USCG fields and receive times are not looked
    at (they belong to a stream, not a line). Never raises.

    Examples
    --------
    >>> line_time_ms("1452468552.938 !AIVDM,1,1,,B,14Wtnn002SGLde:BbrBmdTLF0Vql,0*6E")
    1452468552938
    >>> line_time_ms("!AIVDM,1,1,,B,14Wtnn002SGLde:BbrBmdTLF0Vql,0*6E") is None
    True
    """
    try:
        s = line.strip()
        epoch_ms = None
        if s[:1].isdigit():
            epoch_ms, s = _split_epoch(s)
        if s[:1] == "\\":
            end = s.find("\\", 1)
            if end > 0:
                ok, c_ms, _ = _parse_tag_block(s[1:end])
                if ok and c_ms is not None:
                    return c_ms
        return epoch_ms
    except Exception:  # a helper for replay pacing: bad input just has no time
        return None


def _pghp_ms(fields: list[str]) -> int:
    """Unix ms of ``$PGHP,1,yyyy,m,d,h,m,s,ms,...`` fields (ValueError when malformed)."""
    y, mo, d, h, mi, sec, ms = (int(v) for v in fields[2:9])
    datetime(y, mo, d, h, mi, sec, tzinfo=UTC)  # range check: raises ValueError
    if not 0 <= ms <= 999:
        raise ValueError("millisecond out of range")
    return calendar.timegm((y, mo, d, h, mi, sec, 0, 0, 0)) * 1000 + ms


def _trailing_epoch_ms(tail: str) -> int | None:
    """The last comma field after the checksum when it is a unix time (USCG/AISHub)."""
    last = tail.rsplit(",", 1)[-1].strip()
    if last.isascii() and last.isdigit() and 9 <= len(last) <= 13:  # isdigit alone takes "³" and "١"
        time_ms = epoch_to_ms(float(last))
        return time_ms if time_ms <= MAX_TIME_MS else None
    return None


def _iso(time_ms: int | None) -> str | None:
    if time_ms is None:
        return None
    return (
        datetime.fromtimestamp(time_ms / 1000.0, tz=UTC)
        .isoformat(timespec="milliseconds")
        .replace("+00:00", "Z")
    )


def _num(value: float) -> float | None:
    return None if value != value else value  # NaN -> None


@dataclass(frozen=True)
class DecodeStats:
    """Counts of one decoder's input.

    Every non-blank line is one of: a framing reject (``not_ais``,
    ``bad_checksum``, ``bad_tag_block``, ``malformed_sentence``), a ``$PGHP``
    time line (``time_lines``), a fragment of a complete message
    (``fragments``) or an ``orphan_fragment``, so ``lines`` is their sum.
    ``messages`` counts complete AIS messages (after checksums and
    reassembly; duplicates, ignored types and content rejects included);
    ``positions``/``statics`` the records made; ``untimed`` those of them
    without a time (kept as records with ``records=True``, else rejected as
    ``no_time``); ``ignored`` the messages of other types by type;
    ``rejected`` every reject by reason; ``warnings`` the field warnings by
    reason (kept reports with a COG or heading out of range set to null).
    """

    lines: int = 0
    time_lines: int = 0
    fragments: int = 0
    messages: int = 0
    positions: int = 0
    statics: int = 0
    duplicates: int = 0
    untimed: int = 0
    ignored: dict[int, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    warnings: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The ``deci decode --stats`` JSON object."""
        return {
            "lines": self.lines,
            "time_lines": self.time_lines,
            "fragments": self.fragments,
            "messages": self.messages,
            "positions": self.positions,
            "statics": self.statics,
            "duplicates": self.duplicates,
            "untimed": self.untimed,
            "ignored": {str(k): v for k, v in sorted(self.ignored.items())},
            "rejected": dict(sorted(self.rejected.items())),
            "warnings": dict(sorted(self.warnings.items())),
        }


class _Pending:
    """A multipart message waiting for its next fragment."""

    __slots__ = ("count", "next", "parts", "raws", "time_ms", "seen_ms")

    def __init__(
        self, count: int, payload: str, raw: str, time_ms: int | None, seen_ms: int | None
    ) -> None:
        self.count = count
        self.next = 2
        self.parts = [payload]
        self.raws = [raw]
        self.time_ms = time_ms
        self.seen_ms = seen_ms


_HEX_UPPER = np.full(256, -1, dtype=np.int64)
_HEX_LOWER = np.full(256, -1, dtype=np.int64)
for _c in range(10):
    _HEX_UPPER[48 + _c] = _HEX_LOWER[48 + _c] = _c
for _c in range(6):
    _HEX_UPPER[65 + _c] = _HEX_LOWER[97 + _c] = 10 + _c
_EPOCH_MAX_CHARS = 16  # 15 digits (exact in a double) and a point
_POW10 = np.array([float(10**k) for k in range(_EPOCH_MAX_CHARS)])


@dataclass
class _SimpleLines:
    """What :func:`_simple_lines` found in a batch: a mask and, for its lines, the fields."""

    simple: np.ndarray  # bool per line
    time_ms: np.ndarray  # int64
    pay_start: np.ndarray  # int64, offset of the payload in the batch's bytes
    pay_len: np.ndarray  # int64
    fill: np.ndarray  # int64
    pair: np.ndarray  # bool per line: the first of two lines that make one two-part message


def _next_at(positions: np.ndarray, at: np.ndarray, size: int) -> np.ndarray:
    """The first of the sorted ``positions`` at or after each of ``at`` (``size`` when none)."""
    if not positions.size:
        return np.full(at.shape, size, dtype=np.int64)
    k = np.searchsorted(positions, at)
    return np.where(k < positions.size, positions[np.minimum(k, positions.size - 1)], size)


def _simple_lines(
    text: str, buf: np.ndarray, cx: np.ndarray, starts: np.ndarray, ends: np.ndarray, compiled: bool = True
) -> _SimpleLines:  # fmt: skip
    """The common lines of an ASCII batch, found and cut into fields with array operations.

    A simple line: no blank before it, a tag block with a ``c:`` time (parsed by
    :func:`_parse_tag_block`) or a leading epoch of digits and at most one point (15 digits at
    most, one space after it), then a single-fragment ``!xxVDM``/``!xxVDO`` sentence of seven
    fields with a non-empty payload, a fill of 0-5 and a good checksum (any talker, any channel).
    :meth:`NmeaDecoder._feed` gives such a line the same time, payload and fill; every other line
    is left to it.

    Parameters
    ----------
    text : str
        The batch's lines joined by newlines (ASCII).
    buf : numpy.ndarray
        uint8, ``text``'s bytes.
    cx : numpy.ndarray
        uint8, the prefix XOR of ``buf``.
    starts, ends : numpy.ndarray
        int64, offset of each line in ``buf`` and of its end (excluded).
    """
    n = starts.size
    size = buf.size
    last = max(size - 1, 0)

    def at(index: np.ndarray) -> np.ndarray:
        return buf[np.minimum(index, last)] if size else np.zeros(index.shape, dtype=np.uint8)

    nonempty = ends > starts
    first = at(starts)
    time_ms = np.full(n, -1, dtype=np.int64)
    sentence = np.full(n, size, dtype=np.int64)  # offset of the sentence's "!"

    # tag blocks: the time of each distinct block, parsed once
    tag = nonempty & (first == 92)
    rows = np.flatnonzero(tag)
    compiled = compiled and _compiled is not None
    if rows.size:
        repeat = None  # a block with the bytes of the one before: its time is that one's
        if compiled:
            close = np.empty(rows.size, dtype=np.int64)
            repeat = np.empty(rows.size, dtype=bool)
            _compiled.tag_blocks(buf, starts, ends, rows, close, repeat)
        else:
            close = _next_at(np.flatnonzero(buf == 92), starts[rows] + 1, size)
        inside_ok = close < ends[rows]
        rows, close = rows[inside_ok], close[inside_ok]
        fresh = rows if repeat is None else rows[~repeat[inside_ok]]
        fresh_close = close if repeat is None else close[~repeat[inside_ok]]
        insides = list(map(text.__getitem__, map(slice, (starts[fresh] + 1).tolist(), fresh_close.tolist())))
        parsed_ms: dict[str, int] = {}
        for inside in set(insides):
            parsed = _TAG_CACHE.get(inside)
            if parsed is None:  # as _feed does
                parsed = _parse_tag_block(inside)
                if len(_TAG_CACHE) >= _TAG_CACHE_SIZE:
                    _TAG_CACHE.clear()
                _TAG_CACHE[inside] = parsed
            if parsed[0] and parsed[1] is not None:
                parsed_ms[inside] = parsed[1]
        block_ms = np.fromiter(map(parsed_ms.get, insides, [-1] * len(insides)), dtype=np.int64, count=len(insides))
        if repeat is not None and block_ms.size < rows.size:  # each repeated block takes its first's time
            block_ms = block_ms[np.cumsum(~repeat[inside_ok]) - 1]
        good = block_ms >= 0
        time_ms[rows[good]] = block_ms[good]
        sentence[rows[good]] = close[good] + 1

    # leading epochs: digits and at most one point, then one space; the value is float(token) exactly
    # (an integer below 2**53 divided by a power of ten is one correctly rounded division)
    epoch = nonempty & (first >= 48) & (first <= 57)
    rows = np.flatnonzero(epoch)
    if rows.size:
        other = np.flatnonzero(~(((buf >= 48) & (buf <= 57)) | (buf == 46)))
        stop = _next_at(other, starts[rows], size)
        width = stop - starts[rows]
        ok = (stop < ends[rows]) & (at(stop) == 32) & (width <= _EPOCH_MAX_CHARS)
        rows, stop, width = rows[ok], stop[ok], width[ok]
        column = np.arange(_EPOCH_MAX_CHARS)[None, :]
        inside = column < width[:, None]
        chars = np.where(inside, at(starts[rows, None] + column), 48).astype(np.int64)
        point = chars == 46
        n_points = point.sum(axis=1)
        digits = inside & ~point
        value = np.zeros(rows.size, dtype=np.int64)
        for k in range(_EPOCH_MAX_CHARS):
            d = digits[:, k]
            value = np.where(d, value * 10 + (chars[:, k] - 48), value)
        n_digits = digits.sum(axis=1)
        decimals = np.where(n_points == 1, width - 1 - np.argmax(point, axis=1), 0)
        ok = (n_points <= 1) & (n_digits >= 1) & (n_digits <= 15)
        seconds = value / _POW10[np.minimum(decimals, _EPOCH_MAX_CHARS - 1)]
        ms = np.where(seconds >= EPOCH_MS_THRESHOLD, np.rint(seconds), np.rint(seconds * 1000.0))
        ok &= ms <= MAX_TIME_MS
        rows, stop, ms = rows[ok], stop[ok], ms[ok]
        time_ms[rows] = ms.astype(np.int64)
        sentence[rows] = stop + 1

    if compiled:
        ok_line = np.empty(n, dtype=bool)
        fields = np.zeros((n, 7), dtype=np.int64)
        _compiled.frame_sentences(buf, cx, sentence, ends, _HEX_UPPER, _HEX_LOWER, ok_line, fields)
        rows = np.flatnonzero(ok_line)
        s0 = sentence[rows]
        c = [fields[rows, j] for j in range(6)]
        fill = fields[rows, 6]
    else:
        rows, s0, c, fill = _sentence_fields(buf, cx, sentence, ends, at)
    count_ch, number_ch = at(c[0] + 1), at(c[1] + 1)
    single = (count_ch == 49) & (number_ch == 49)  # 1 of 1
    # two-part messages: a "2 of 2" line right after its "1 of 2" of the same talker, sequence id and
    # channel (the same bytes from the fragment number's comma to the payload's)
    first_part = (count_ch == 50) & (number_ch == 49)
    second_part = (count_ch == 50) & (number_ch == 50)
    pair = np.zeros(n, dtype=bool)
    first_at = np.flatnonzero(first_part[:-1] & second_part[1:] & (rows[1:] == rows[:-1] + 1))
    if first_at.size:
        a, b = first_at, first_at + 1  # indices into rows
        key_len = c[4][a] - c[2][a]
        same = (key_len == c[4][b] - c[2][b]) & (key_len <= _PAIR_KEY_MAX_CHARS)
        same &= (at(s0[a] + 1) == at(s0[b] + 1)) & (at(s0[a] + 2) == at(s0[b] + 2))  # talker
        column = np.arange(_PAIR_KEY_MAX_CHARS)[None, :]
        in_key = column < key_len[:, None]
        same &= (~in_key | (at(c[2][a][:, None] + column) == at(c[2][b][:, None] + column))).all(axis=1)
        pair[rows[a[same]]] = True
    simple = np.zeros(n, dtype=bool)
    simple[rows[single]] = True
    return _SimpleLines(
        simple=simple,
        time_ms=time_ms,
        pay_start=_scatter(n, rows, c[4] + 1),
        pay_len=_scatter(n, rows, c[5] - c[4] - 1),
        fill=_scatter(n, rows, fill),
        pair=pair,
    )


def _sentence_fields(
    buf: np.ndarray, cx: np.ndarray, sentence: np.ndarray, ends: np.ndarray, at: Callable[[np.ndarray], np.ndarray]
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], np.ndarray]:  # fmt: skip
    """The sentence checks of :func:`_simple_lines` with numpy (the reference of ``frame_sentences``).

    Returns the lines that pass, their sentences' offsets, the offsets of their six commas and their fills.
    """
    size = buf.size
    last = max(size - 1, 0)
    rows = np.flatnonzero((sentence < ends) & (at(sentence) == 33))
    s0 = sentence[rows]
    e0 = ends[rows]
    star = _next_at(np.flatnonzero(buf == 42), s0, size)
    commas = np.flatnonzero(buf == 44)
    k0 = np.searchsorted(commas, s0)
    ok = (star + 2 < e0) & (np.searchsorted(commas, star) - k0 == 6)
    c = [commas[np.minimum(k0 + j, max(commas.size - 1, 0))] if commas.size else s0 for j in range(6)]
    ok &= c[0] == s0 + 6
    ok &= (at(s0 + 3) == 86) & (at(s0 + 4) == 68) & ((at(s0 + 5) == 77) | (at(s0 + 5) == 79))  # VDM, VDO
    ok &= (c[1] == c[0] + 2) & (c[2] == c[1] + 2)  # one-character fragment count and number
    ok &= c[5] > c[4] + 1  # a payload
    fill = at(c[5] + 1).astype(np.int64) - 48
    ok &= (star == c[5] + 2) & (fill >= 0) & (fill <= 5)
    h1, h2 = at(star + 1), at(star + 2)
    up1, up2, lo1, lo2 = _HEX_UPPER[h1], _HEX_UPPER[h2], _HEX_LOWER[h1], _HEX_LOWER[h2]
    want = np.where((up1 >= 0) & (up2 >= 0), up1 * 16 + up2, np.where((lo1 >= 0) & (lo2 >= 0), lo1 * 16 + lo2, -1))
    got = (cx[np.maximum(star - 1, 0)] ^ cx[np.minimum(s0, last)]).astype(np.int64)
    ok &= want == got
    return rows[ok], s0[ok], [column[ok] for column in c], fill[ok]


def _scatter(n: int, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.zeros(n, dtype=np.int64)
    out[rows] = values
    return out


class _Batch:
    """One :meth:`NmeaDecoder.feed_lines` batch: its text, bytes, lines and the fields of its simple lines."""

    __slots__ = ("buf", "found", "lines", "text")

    def __init__(self, text: str, buf: np.ndarray, lines: list[str], found: _SimpleLines) -> None:
        self.text = text
        self.buf = buf
        self.lines = lines
        self.found = found


class _Chunk:
    """Simple lines of one batch waiting for the fast decoder: their line numbers in the batch, in order.

    The payload of line ``i`` is ``buf[pay_start[i] : pay_start[i] + pay_len[i]]`` of the batch's
    bytes (``batch.found``); its time (also its reject minute) is ``time_ms[i]``.
    """

    __slots__ = ("batch", "line_idx")

    def __init__(self, batch: _Batch, line_idx: list[int]) -> None:
        self.batch = batch
        self.line_idx = line_idx

    def __len__(self) -> int:
        return len(self.line_idx)


class _QueuedBatch:
    """The fast path's queue (single messages and chunks, in order) as the columns :meth:`NmeaDecoder._flush` reads."""

    def __init__(self, items: list[tuple[str, int, int | None, int | None, str] | _Chunk], chunks: int) -> None:
        # consecutive single messages make one segment (a list of tuples), each chunk another
        segments: list[list[tuple[str, int, int | None, int | None, str]] | _Chunk] = []
        if chunks == 0:  # single messages only (fed line by line)
            segments.append(items)  # type: ignore[arg-type]
            items = []
        for item in items:
            if isinstance(item, _Chunk):
                segments.append(item)
            elif segments and isinstance(segments[-1], list):
                segments[-1].append(item)
            else:
                segments.append([item])
        self._segments = segments
        sizes = [len(seg) for seg in segments]
        self._offsets = [0, *itertools.accumulate(sizes)]
        n = self._offsets[-1]
        self.lengths = np.empty(n, dtype=np.int64)
        self.fills = np.empty(n, dtype=np.int64)
        self.time_ms = np.empty(n, dtype=np.int64)
        self.timed = np.ones(n, dtype=bool)
        self._whens = np.empty(n, dtype=np.int64)
        self._has_when = np.ones(n, dtype=bool)
        # where each message's payload starts in self.buffer (the batches' bytes and the singles', end to end)
        self._src = np.empty(n, dtype=np.int64)
        singles: list[tuple[str, int, int | None, int | None, str]] = []
        at: list[int] = []
        by_batch: dict[int, tuple[_Batch, list[int], list[int]]] = {}
        for seg, a, b in zip(segments, self._offsets[:-1], self._offsets[1:], strict=True):
            if isinstance(seg, _Chunk):
                entry = by_batch.get(id(seg.batch))
                if entry is None:
                    entry = by_batch[id(seg.batch)] = (seg.batch, [], [])
                entry[1].extend(seg.line_idx)
                entry[2].extend(range(a, b))
            else:
                singles.extend(seg)
                at.extend(range(a, b))
        buffers: list[np.ndarray] = []
        base = 0
        for batch, line_idx, where in by_batch.values():
            f = batch.found
            idx = np.asarray(line_idx, dtype=np.int64)
            pos = np.asarray(where, dtype=np.int64)
            self.lengths[pos] = f.pay_len[idx]
            self.fills[pos] = f.fill[idx]
            self.time_ms[pos] = self._whens[pos] = f.time_ms[idx]
            self._src[pos] = f.pay_start[idx] + base
            buffers.append(batch.buf)
            base += batch.buf.size
        if singles:  # the single messages, all at once
            payload, fill, time_ms, when, _ = zip(*singles, strict=True)
            lengths = np.fromiter(map(len, payload), dtype=np.int64, count=len(payload))
            self.lengths[at] = lengths
            self.fills[at] = fill
            self.time_ms[at] = [-1 if t is None else t for t in time_ms]
            self.timed[at] = [t is not None for t in time_ms]
            self._whens[at] = [-1 if t is None else t for t in when]
            self._has_when[at] = [t is not None for t in when]
            self._src[at] = base + np.cumsum(lengths) - lengths
            buffers.append(np.frombuffer("".join(payload).encode("ascii"), dtype=np.uint8))
        self.buffer = buffers[0] if len(buffers) == 1 else np.concatenate(buffers)
        """uint8, the bytes of the batches and single payloads of the queue; payload ``i`` at ``starts[i]``."""
        self.starts = self._src

    def _locate(self, i: int) -> tuple[list[tuple[str, int, int | None, int | None, str]] | _Chunk, int]:
        k = bisect.bisect_right(self._offsets, i) - 1
        return self._segments[k], i - self._offsets[k]

    def payload(self, i: int) -> str:
        """Payload of message ``i``."""
        seg, j = self._locate(i)
        if isinstance(seg, _Chunk):
            f, k = seg.batch.found, seg.line_idx[j]
            a = int(f.pay_start[k])
            return seg.batch.text[a : a + int(f.pay_len[k])]
        return seg[j][0]

    def raw(self, i: int) -> str:
        """Raw line(s) of message ``i``."""
        seg, j = self._locate(i)
        if isinstance(seg, _Chunk):
            k = seg.line_idx[j]
            lines = seg.batch.lines
            return lines[k] + "\n" + lines[k + 1] if seg.batch.found.pair[k] else lines[k]
        return seg[j][4]

    def times(self, i: int) -> int | None:
        """Time of message ``i`` (None when it has none)."""
        return int(self.time_ms[i]) if self.timed[i] else None

    def whens(self, i: int) -> int | None:
        """Reject minute's time of message ``i`` (None: in no minute)."""
        return int(self._whens[i]) if self._has_when[i] else None


class NmeaDecoder:
    """Streaming decoder of NMEA AIS lines into position and static records.

    Parameters
    ----------
    dedup_window_s : float
        Same payload within this many seconds of its first reception = one report.
    fragment_expiry_s : float
        Pending multipart fragments older than this (feed time) are orphans.
    rejects : RejectCounter, optional
        Where rejects are counted (and kept, when it has a file); a private
        one otherwise.
    source : str
        Name of the input, written with every kept reject and part of the
        multipart key.
    records : bool
        Also keep every record as a ``deci decode`` JSON object for
        :meth:`take_records`, untimed ones included (then they are counted
        as ``untimed``, not rejected). Off, an untimed record is a
        ``no_time`` reject.
    trailing_epoch : bool
        Take the unix time after the checksum (USCG/AISHub) as a time source
        (after ``$PGHP``, before the receive time). Off by default.

    Notes
    -----
    :meth:`feed` never raises on bad input: every line that gives no record
    is counted by reason. Rejects of a line without its own time go to the
    minute of the latest time seen on the feed in :meth:`take_minute_counts`
    (before any time is seen they are in the counts only).
    """

    def __init__(
        self,
        *,
        dedup_window_s: float = 10.0,
        fragment_expiry_s: float = 10.0,
        rejects: RejectCounter | None = None,
        source: str = "",
        records: bool = False,
        trailing_epoch: bool = False,
        decoder: str = "fast",
    ) -> None:
        if decoder not in DECODERS:
            raise InputError(f"decoder must be one of {', '.join(DECODERS)}, got {decoder!r}")
        if not dedup_window_s >= 0:
            raise InputError(f"dedup_window_s must be >= 0 seconds, got {dedup_window_s!r}")
        if not fragment_expiry_s > 0:
            raise InputError(f"fragment_expiry_s must be > 0 seconds, got {fragment_expiry_s!r}")
        self.dedup_window_ms = int(round(dedup_window_s * 1000))
        self.fragment_expiry_ms = int(round(fragment_expiry_s * 1000))
        self.rejects = rejects if rejects is not None else RejectCounter()
        self._source = source
        self.keep_records = records
        self.trailing_epoch = trailing_epoch
        self.decoder = decoder
        self._fast = decoder == "fast"
        # the fast path's batch of complete messages, in order: single messages as (payload, fill, time,
        # reject minute, raw), and the simple lines of a feed_lines batch as one _Chunk each
        self._queue: list[tuple[str, int, int | None, int | None, str] | _Chunk] = []
        self._queued = 0  # messages in the queue
        self._chunks = 0  # chunks in the queue
        self._pend: list[int] = []  # simple lines of the current feed_lines batch to queue next, in order
        self._pend_batch: _Batch | None = None

        self._cx: bytes | None = None  # feed_lines: prefix XOR of the batch's bytes, and the line's offset
        self._cx_off = 0
        self._pending: dict[tuple, _Pending] = {}
        self._pghp_ms: int | None = None
        self._latest_ms: int | None = None
        self._next_expiry_ms: int | None = None
        self._seen: dict[str, int] = {}
        self._seen_old: dict[str, int] = {}
        self._seen_since_ms: int | None = None

        self._lines = 0
        self._time_lines = 0
        self._fragments = 0
        self._messages = 0
        self._positions = 0
        self._statics = 0
        self._duplicates = 0
        self._untimed = 0
        self._ignored: Counter[int] = Counter()
        self._rejected: Counter[str] = Counter()
        self._warned: Counter[str] = Counter()
        # per minute of report time (minute index = time_ms // MINUTE_MS), and the last one used
        self._minutes: dict[int, MinuteCounts] = {}
        self._minute_key: int | None = None
        self._minute_row = MinuteCounts()

        self._p_cols = _PositionColumns()
        self._s_cols = _StaticColumns()
        self._type24: dict[int, _Type24Parts] = {}
        # the records kept for take_records: (maker, its arguments), made into JSON objects on take
        self._records: list[tuple[Callable[..., dict[str, Any]], tuple[Any, ...]]] = []

    @property
    def source(self) -> str:
        """Name of the input, written with every kept reject."""
        return self._source

    @source.setter
    def source(self, name: str) -> None:
        self._flush()  # the batch's rejects are the previous input's
        self._source = name

    # ------------------------------------------------------------------ counts

    def _minute(self, time_ms: int) -> MinuteCounts:
        key = time_ms // MINUTE_MS
        if key != self._minute_key:
            row = self._minutes.get(key)
            if row is None:
                row = self._minutes[key] = MinuteCounts()
            self._minute_key = key
            self._minute_row = row
        return self._minute_row

    def _reject(self, reason: Reason, raw: Any, time_ms: int | None) -> None:
        self._reject_at(reason, raw, time_ms if time_ms is not None else self._latest_ms)

    def _reject_at(self, reason: Reason, raw: Any, when: int | None) -> None:
        """Count a reject in the minute of ``when`` (in no minute when None)."""
        self.rejects.add(reason, raw, source=self._source)
        self._rejected[reason] += 1
        if when is not None:
            row = self._minute(when)
            row.rejected += 1
            row.rejects[str(reason)] += 1

    def _warn(self, reason: Reason, raw: Any, time_ms: int | None) -> None:
        """Count a field warning (:data:`ingest.records.FIELD_WARNINGS`) of a kept report."""
        self._warn_at(reason, raw, time_ms if time_ms is not None else self._latest_ms)

    def _warn_at(self, reason: Reason, raw: Any, when: int | None) -> None:
        self.rejects.warn(reason, raw, source=self._source)
        self._warned[str(reason)] += 1
        if when is not None:
            self._minute(when).warn(str(reason))

    def reject(self, reason: Reason | str, raw: Any = None) -> None:
        """Count input dropped before it reached :meth:`feed` (an over-long line a source cut off).

        It goes to the minute of the latest time seen on the feed, as a line without a time does.
        """
        self._reject(Reason(reason), raw, None)

    # ------------------------------------------------------------------ framing

    def feed(self, line: str, receive_time_ms: int | None = None) -> None:
        """Take one line; never raises on bad input (it is counted by reason)."""
        try:
            self._feed(line, receive_time_ms)
        except Exception:  # last line of defence: a worker must never die on a line
            self._reject(Reason.MALFORMED_SENTENCE, line, None)

    def feed_lines(self, lines: list[str], receive_times_ms: list[int | None] | None = None) -> None:
        """Take a batch of lines: :meth:`feed` on each (with its receive time, when given).

        The same results as :meth:`feed` line by line; the checksums of an all-ASCII batch come
        from one prefix XOR of the batch's bytes (numpy) instead of one reduction per line, and with
        the fast decoder its simple lines (:func:`_simple_lines`) are found and cut into fields with
        array operations, their payloads go to the decoder as offsets into the batch's bytes.
        """
        text = "\n".join(lines)
        cx = None
        if text.isascii() and len(text) < 1 << 26:
            buf = np.frombuffer(text.encode("ascii"), dtype=np.uint8)
            cx_arr = np.bitwise_xor.accumulate(buf)
            cx = cx_arr.tobytes()
            if self._fast and lines:
                self._cx = cx
                try:
                    self._feed_batch(text, buf, cx_arr, lines, receive_times_ms)
                finally:
                    self._cx = None
                return
        self._cx = cx
        off = 0
        try:
            for i, line in enumerate(lines):
                self._cx_off = off
                try:
                    self._feed(line, None if receive_times_ms is None else receive_times_ms[i])
                except Exception:  # last line of defence, as in feed
                    self._reject(Reason.MALFORMED_SENTENCE, line, None)
                off += len(line) + 1
        finally:
            self._cx = None

    def _feed_batch(
        self, text: str, buf: np.ndarray, cx: np.ndarray, lines: list[str], receive_times_ms: list[int | None] | None
    ) -> None:  # fmt: skip
        """:meth:`feed_lines` of an ASCII batch with the fast decoder.

        The simple lines and the two-line messages (a "1 of 2" line right after which comes its
        "2 of 2", within the fragment expiry) take what :meth:`_feed` and :meth:`_message` do to
        them with their fields already cut (time, payload offsets, fill): the feed time, the
        fragment bookkeeping, the duplicate memo and the queue, in line order; their line, message,
        duplicate and per-minute counts are added for the whole batch. Between two other lines
        (which go to :meth:`_feed` where they are, so every reject keeps its place) they are taken
        as one run (:meth:`_run`) with no pending fragment, or one by one (:meth:`_by_line`).
        """
        n = len(lines)
        lengths = np.fromiter(map(len, lines), dtype=np.int64, count=n)
        starts = np.zeros(n, dtype=np.int64)
        np.cumsum(lengths[:-1] + 1, out=starts[1:])
        try:
            found = _simple_lines(text, buf, cx, starts, starts + lengths)
        except Exception:  # never expected; every line then takes the per-line framing
            log.exception("feed_lines: a batch of %d lines left to the per-line framing", n)
            zeros = np.zeros(n, dtype=np.int64)
            found = _SimpleLines(np.zeros(n, dtype=bool), zeros - 1, zeros, zeros, zeros, np.zeros(n, dtype=bool))
        pair = found.pair
        k = np.flatnonzero(pair)
        if k.size:  # the second part must come before the first's fragment expiry
            pair[k[found.time_ms[k + 1] > found.time_ms[k] + self.fragment_expiry_ms]] = False
            k = np.flatnonzero(pair)
        second = np.zeros(n, dtype=bool)
        second[1:] = pair[:-1]
        quick = found.simple | pair | second
        if k.size:  # a pair's payload (both parts, end to end) after the batch's text, at its first line
            joined = [
                text[a1 : a1 + n1] + text[a2 : a2 + n2]
                for a1, n1, a2, n2 in zip(
                    found.pay_start[k].tolist(), found.pay_len[k].tolist(),
                    found.pay_start[k + 1].tolist(), found.pay_len[k + 1].tolist(), strict=True,
                )
            ]  # fmt: skip
            sizes = found.pay_len[k] + found.pay_len[k + 1]
            found.pay_start[k] = len(text) + np.cumsum(sizes) - sizes
            found.pay_len[k] = sizes
            found.fill[k] = found.fill[k + 1]  # the last fragment's fill
            text += "".join(joined)
            buf = np.frombuffer(text.encode("ascii"), dtype=np.uint8)
        batch = _Batch(text, buf, lines, found)
        pay_end = found.pay_start + found.pay_len
        payloads = list(map(text.__getitem__, map(slice, found.pay_start.tolist(), pay_end.tolist())))
        quick_l = quick.tolist()
        starts_l = starts.tolist()
        self._pend = []
        self._pend_batch = batch
        dups: list[int] = []
        pairs_done: list[int] = []
        start = 0
        for other in [*np.flatnonzero(~quick).tolist(), n]:
            if other > start:
                if self._pending:
                    self._by_line(batch, start, other, payloads, quick_l, starts_l, receive_times_ms, dups)
                else:
                    self._run(batch, start, other, payloads, dups, pairs_done)
            if other == n:
                break
            if other and quick_l[other - 1]:  # a line with its own time since the last other line used any $PGHP time
                self._pghp_ms = None
            self._cx_off = starts_l[other]
            line = lines[other]
            try:
                self._feed(line, None if receive_times_ms is None else receive_times_ms[other])
            except Exception:  # last line of defence, as in feed
                self._reject(Reason.MALFORMED_SENTENCE, line, None)
            start = other + 1
        if quick_l[-1]:
            self._pghp_ms = None
        if self._pend:
            self._close_pend()
        self._pend_batch = None
        # the counts of the simple lines and of the pairs taken by _run, for the whole batch
        simple = found.simple
        n_simple = int(simple.sum())
        self._lines += n_simple + 2 * len(pairs_done)
        self._fragments += n_simple + 2 * len(pairs_done)
        self._messages += n_simple + len(pairs_done)
        self._duplicates += len(dups)
        if n_simple or pairs_done:
            at = np.concatenate([found.time_ms[simple], found.time_ms[pairs_done]])
            minutes, counts = np.unique(at // MINUTE_MS, return_counts=True)
            for key, count in zip(minutes.tolist(), counts.tolist(), strict=True):
                self._minute(key * MINUTE_MS).messages += count
        if dups:
            minutes, counts = np.unique(found.time_ms[dups] // MINUTE_MS, return_counts=True)
            for key, count in zip(minutes.tolist(), counts.tolist(), strict=True):
                self._minute(key * MINUTE_MS).duplicates += count

    def _by_line(
        self, batch: _Batch, a: int, b: int, payloads: list[str], quick_l: list[bool], starts_l: list[int],
        receive_times_ms: list[int | None] | None, dups: list[int],
    ) -> None:  # fmt: skip
        """Lines ``a`` to ``b`` of a batch one by one: the simple ones here, the pairs' lines by :meth:`_feed`."""
        found = batch.found
        simple_l = found.simple[a:b].tolist()
        time_l = found.time_ms[a:b].tolist()
        window = self.dedup_window_ms
        seen, old, since = self._seen, self._seen_old, self._seen_since_ms
        # since - window <= t <= since + window: the current generation of the memo (none yet: empty)
        low, high = (1, 0) if since is None else (since - window, since + window)
        latest = -1 if self._latest_ms is None else self._latest_ms  # report times are >= 0
        pending = self._pending  # changed in place only
        pend = self._pend
        left = FAST_BATCH - self._queued - len(pend)  # messages the queue takes before it is decoded
        for i, is_simple, t in zip(range(a, b), simple_l, time_l, strict=True):
            if is_simple:
                if t > latest:
                    latest = t
                    if pending and (self._next_expiry_ms is None or t >= self._next_expiry_ms):
                        self._latest_ms = t
                        self._expire(t)
                if not low <= t <= high:
                    old = seen
                    seen = {}
                    since = t
                    low, high = t - window, t + window
                payload = payloads[i]
                first = seen.get(payload)
                if first is None:
                    first = old.get(payload)
                if first is not None and first - window <= t <= first + window:
                    dups.append(i)
                    continue
                seen[payload] = t
                pend.append(i)
                left -= 1
                if not left:
                    self._seen, self._seen_old, self._seen_since_ms = seen, old, since
                    if latest >= 0:
                        self._latest_ms = latest
                    self._flush()
                    pend = self._pend = []
                    left = FAST_BATCH
                continue
            # a line of a two-part message, as any other line
            self._seen, self._seen_old, self._seen_since_ms = seen, old, since
            if latest >= 0:
                self._latest_ms = latest
            if i and quick_l[i - 1]:
                self._pghp_ms = None
            self._cx_off = starts_l[i]
            line = batch.lines[i]
            try:
                self._feed(line, None if receive_times_ms is None else receive_times_ms[i])
            except Exception:  # last line of defence, as in feed
                self._reject(Reason.MALFORMED_SENTENCE, line, None)
            seen, old, since = self._seen, self._seen_old, self._seen_since_ms
            low, high = (1, 0) if since is None else (since - window, since + window)
            latest = -1 if self._latest_ms is None else self._latest_ms
            pend = self._pend
            left = FAST_BATCH - self._queued - len(pend)
        self._seen, self._seen_old, self._seen_since_ms = seen, old, since
        if latest >= 0:
            self._latest_ms = latest

    def _run(
        self, batch: _Batch, a: int, b: int, payloads: list[str], dups: list[int], pairs_done: list[int]
    ) -> None:  # fmt: skip
        """Lines ``a`` to ``b`` of a batch, simple lines and pairs only, with no fragment pending: with arrays.

        The same as :meth:`_by_line` (and :meth:`_feed` on the pairs' lines) step by step:

        * feed time: the latest line time; no fragment is pending between two pairs, so none
          expires, and what :meth:`_feed` leaves of a pair is the next expiry time, followed pair by pair;
        * duplicates: the memo's generations start at the same messages (a scan over the times);
          within one generation a run of distinct payloads is looked up at once, one holding a
          payload twice goes message by message;
        * queue: the messages as chunks of the batch's bytes (a pair's payload is after the
          batch's text, :meth:`_feed_batch`), decoded every :data:`FAST_BATCH` messages.
        """
        found = batch.found
        pair = found.pair
        line_t = found.time_ms[a:b]
        item = np.flatnonzero(found.simple[a:b] | pair[a:b]) + a  # a message's (first) line
        item_pair = pair[item]
        times = found.time_ms[item]  # a pair's time is its first part's
        latest0 = -1 if self._latest_ms is None else self._latest_ms
        expiry = self.fragment_expiry_ms
        if item_pair.any():  # the fragment bookkeeping of _feed, pair by pair
            before = np.maximum.accumulate(np.concatenate([[latest0], line_t]))  # latest before each line
            next_ms = self._next_expiry_ms
            first_lines = item[item_pair].tolist()
            for i in first_lines:
                t1, t2 = int(found.time_ms[i]), int(found.time_ms[i + 1])
                after_first = max(int(before[i - a]), t1)
                if next_ms is None:
                    next_ms = after_first + expiry
                if t2 > after_first and t2 >= next_ms:  # _expire(t2) keeps the pair's first part
                    next_ms = t1 + expiry + 1
            self._next_expiry_ms = next_ms
            pairs_done.extend(first_lines)
        top = int(line_t.max())
        if top > latest0:
            self._latest_ms = top

        item_l = item.tolist()
        dup = self._duplicates_of(list(map(payloads.__getitem__, item_l)), times)
        if dup.any():
            dups.extend(item[dup].tolist())
            kept_lines = item[~dup].tolist()
        else:
            kept_lines = item_l
        s = 0
        end = len(kept_lines)
        while s < end:  # one chunk of the batch's bytes, decoded whenever the queue is full
            take = min(end - s, FAST_BATCH - self._queued - len(self._pend))
            self._pend.extend(kept_lines[s : s + take])
            s += take
            if self._queued + len(self._pend) >= FAST_BATCH:
                self._flush()

    def _duplicates_of(self, messages: list[str], times: np.ndarray) -> np.ndarray:
        """Which of ``messages`` (payloads, timed, in order) are duplicates; the memo updated as :meth:`_message` does."""
        m = len(messages)
        dup = np.zeros(m, dtype=bool)
        window = self.dedup_window_ms
        seen, old, since = self._seen, self._seen_old, self._seen_since_ms
        time_l = times.tolist()

        def one_by_one(lo: int, hi: int) -> None:
            nonlocal seen, old, since
            low, high = (1, 0) if since is None else (since - window, since + window)
            for k in range(lo, hi):
                t = time_l[k]
                if not low <= t <= high:
                    old = seen
                    seen = {}
                    since = t
                    low, high = t - window, t + window
                payload = messages[k]
                first = seen.get(payload)
                if first is None:
                    first = old.get(payload)
                if first is not None and first - window <= t <= first + window:
                    dup[k] = True
                else:
                    seen[payload] = t

        pos = 0
        generations = 0
        while pos < m:
            if window >= _NOT_SEEN_MS // -2 or generations > _MAX_GENERATIONS or m - pos < _FEW_MESSAGES:
                one_by_one(pos, m)  # many generations or few messages: array operations would cost more
                break
            if since is None:
                stop = pos
            else:
                rest = times[pos:]
                out = np.flatnonzero((rest < since - window) | (rest > since + window))
                stop = pos + int(out[0]) if out.size else m
                if stop - pos < _FEW_MESSAGES and stop < m:  # short generations: message by message from here
                    one_by_one(pos, m)
                    break
            if stop > pos:  # one generation of the memo
                part = messages[pos:stop]
                if len(set(part)) < len(part):
                    one_by_one(pos, stop)
                else:
                    first = np.fromiter(
                        map(seen.get, part, map(old.get, part, itertools.repeat(_NOT_SEEN_MS))),
                        dtype=np.int64, count=stop - pos,
                    )  # fmt: skip
                    t = times[pos:stop]
                    d = np.abs(t - first) <= window
                    dup[pos:stop] = d
                    if d.any():
                        keep = np.flatnonzero(~d).tolist()
                        seen.update(zip(map(part.__getitem__, keep), map(time_l[pos:stop].__getitem__, keep), strict=True))
                    else:
                        seen.update(zip(part, time_l[pos:stop], strict=True))
            if stop < m:
                old = seen
                seen = {}
                since = time_l[stop]
                generations += 1
            pos = stop  # the next scan starts at the new generation's first message
        self._seen, self._seen_old, self._seen_since_ms = seen, old, since
        return dup

    def _close_pend(self) -> None:
        """Move the simple lines waiting in ``_pend`` to the queue as one chunk."""
        assert self._pend_batch is not None
        self._queue.append(_Chunk(self._pend_batch, self._pend))
        self._queued += len(self._pend)
        self._chunks += 1
        self._pend = []

    def _feed(self, line: str, receive_time_ms: int | None) -> None:
        s = line.strip()
        if not s:
            return
        self._lines += 1
        c = s[0]
        # a line without leading blanks: s stays a suffix of it, at len(line) - len(s) - trailing blanks
        n_stripped = len(s) if line[0] == c else -1
        epoch_ms = None
        tag_ms = None
        if c != "!":
            if c.isdigit():
                epoch_ms, s = _split_epoch(s)
                if epoch_ms is None:
                    self._reject(Reason.NOT_AIS, line, None)
                    return
                c = s[0]
            if c == "\\":
                end = s.find("\\", 1)
                if end < 0:
                    self._reject(Reason.BAD_TAG_BLOCK, line, epoch_ms)
                    return
                inside = s[1:end]
                parsed = _TAG_CACHE.get(inside)
                if parsed is None:
                    parsed = _parse_tag_block(inside)
                    if len(_TAG_CACHE) >= _TAG_CACHE_SIZE:
                        _TAG_CACHE.clear()
                    _TAG_CACHE[inside] = parsed
                ok, tag_ms, _ = parsed
                if not ok:
                    self._reject(Reason.BAD_TAG_BLOCK, line, epoch_ms)
                    return
                s = s[end + 1 :]
                if not s:
                    self._reject(
                        Reason.MALFORMED_SENTENCE, line, tag_ms if tag_ms is not None else epoch_ms
                    )
                    return
                c = s[0]
            if c != "!" and c != "$":
                self._reject(Reason.NOT_AIS, line, epoch_ms)
                return

        star = s.find("*")
        if star < 0:
            kind = s[3:6]
            reason = (
                Reason.MALFORMED_SENTENCE if kind in _VDM or s[1:5] == "PGHP" else Reason.NOT_AIS
            )
            self._reject(reason, line, tag_ms if tag_ms is not None else epoch_ms)
            return
        body = s[1:star]
        fields = body.split(",")
        head = fields[0]
        time_ms = tag_ms if tag_ms is not None else epoch_ms
        if head[2:] not in _VDM or len(head) != 5:
            if head == "PGHP" and len(fields) > 1 and fields[1] == "1":
                self._gatehouse(line, body, fields, s[star + 1 : star + 3], time_ms)
            else:
                self._reject(Reason.NOT_AIS, line, time_ms)
            return

        if time_ms is None:
            if self._pghp_ms is not None:
                time_ms = self._pghp_ms
                self._pghp_ms = None
            elif self.trailing_epoch and len(s) > star + 3:
                time_ms = _trailing_epoch_ms(s[star + 3 :])
            if time_ms is None:
                time_ms = receive_time_ms
        elif self._pghp_ms is not None:
            self._pghp_ms = None

        want = _HEX.get(s[star + 1 : star + 3])
        cx = self._cx
        if cx is not None and n_stripped >= 0:  # feed_lines of an ASCII batch: the prefix XOR of its bytes
            if want is None:
                self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
                return
            start = self._cx_off + n_stripped - len(s)  # s[0] in the batch
            got = cx[start + star - 1] ^ cx[start]  # XOR of s[1:star]
        else:
            try:
                raw = body.encode("ascii")
            except UnicodeEncodeError:
                self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
                return
            if want is None:
                self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
                return
            got = reduce(xor, raw, 0)
        if got != want:
            self._reject(Reason.BAD_CHECKSUM, line, time_ms)
            return

        if len(fields) != 7:
            self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
            return
        _, n_str, i_str, seq, channel, payload, fill_str = fields
        count = _SMALL.get(n_str)
        number = _SMALL.get(i_str)
        fill = _SMALL.get(fill_str)
        if (
            count is None
            or number is None
            or fill is None
            or not 1 <= number <= count
            or fill > 5
            or not payload
        ):
            self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
            return

        if time_ms is not None:
            latest = self._latest_ms
            if latest is None or time_ms > latest:
                self._latest_ms = time_ms
                if self._pending and (
                    self._next_expiry_ms is None or time_ms >= self._next_expiry_ms
                ):
                    self._expire(time_ms)

        if count == 1:
            self._fragments += 1
            self._message(payload, fill, time_ms, line)
            return

        key = (head[:2], channel, seq)
        pending = self._pending
        if number == 1:
            old = pending.get(key)
            if old is not None:
                self._orphan(old)
            pending[key] = _Pending(
                count, payload, line, time_ms, time_ms if time_ms is not None else self._latest_ms
            )
            if self._next_expiry_ms is None and self._latest_ms is not None:
                self._next_expiry_ms = self._latest_ms + self.fragment_expiry_ms
            return
        p = pending.get(key)
        if p is None or p.count != count or p.next != number:
            if p is not None:
                del pending[key]
                self._orphan(p)
            self._reject(Reason.ORPHAN_FRAGMENT, line, time_ms)
            return
        p.parts.append(payload)
        p.raws.append(line)
        p.next += 1
        if p.time_ms is None:
            p.time_ms = time_ms
        if number == count:
            del pending[key]
            self._fragments += count
            self._message("".join(p.parts), fill, p.time_ms, "\n".join(p.raws))

    def _gatehouse(
        self, line: str, body: str, fields: list[str], hh: str, time_ms: int | None
    ) -> None:
        want = _HEX.get(hh)
        try:
            raw = body.encode("ascii")
        except UnicodeEncodeError:
            raw = None
        if want is None or raw is None:
            self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
            return
        if reduce(xor, raw, 0) != want:
            self._reject(Reason.BAD_CHECKSUM, line, time_ms)
            return
        try:
            self._pghp_ms = _pghp_ms(fields)
        except (ValueError, TypeError, OverflowError):
            self._reject(Reason.MALFORMED_SENTENCE, line, time_ms)
            return
        self._time_lines += 1

    def _orphan(self, p: _Pending) -> None:
        for raw in p.raws:
            self._reject(Reason.ORPHAN_FRAGMENT, raw, p.time_ms)

    def _expire(self, now_ms: int) -> None:
        """Drop pending messages first seen more than ``fragment_expiry_ms`` before ``now_ms``."""
        limit = now_ms - self.fragment_expiry_ms
        oldest = None
        for key, p in list(self._pending.items()):
            if p.seen_ms is None:
                continue
            if p.seen_ms < limit:
                del self._pending[key]
                self._orphan(p)
            elif oldest is None or p.seen_ms < oldest:
                oldest = p.seen_ms
        self._next_expiry_ms = None if oldest is None else oldest + self.fragment_expiry_ms + 1

    def finish(self) -> None:
        """End of input: every pending fragment is an orphan."""
        self._flush()
        for p in self._pending.values():
            self._orphan(p)
        self._pending.clear()
        self._next_expiry_ms = None
        self._pghp_ms = None

    # ------------------------------------------------------------------ messages

    def _message(self, payload: str, fill: int, time_ms: int | None, raw: str) -> None:
        self._messages += 1
        row = None
        if time_ms is not None:
            row = (
                self._minute_row if time_ms // MINUTE_MS == self._minute_key else self._minute(time_ms)
            )
            row.messages += 1
            # duplicates: generations of dedup_window_ms keep the memo bounded
            since = self._seen_since_ms
            if since is None or abs(time_ms - since) > self.dedup_window_ms:
                self._seen_old = self._seen
                self._seen = {}
                self._seen_since_ms = time_ms
            first = self._seen.get(payload)
            if first is None:
                first = self._seen_old.get(payload)
            if first is not None and abs(time_ms - first) <= self.dedup_window_ms:
                self._duplicates += 1
                row.duplicates += 1
                return
            self._seen[payload] = time_ms

        if self._fast:
            if self._pend:
                self._close_pend()
            self._queue.append((payload, fill, time_ms, time_ms if time_ms is not None else self._latest_ms, raw))
            self._queued += 1
            if self._queued >= FAST_BATCH:
                self._flush()
            return

        try:
            bv = bit_vector(payload.encode("ascii"), fill)
            ais_id = _TYPE_OF_FIRST.get(payload[0])
            if ais_id is None:
                ais_id = bv.get(0, 6)
            msg = MSG_CLASS[ais_id].from_vector(bv)
        except Exception:  # pyais raises many kinds on corrupt payloads
            self._reject(Reason.DECODE_ERROR, raw, time_ms)
            return

        if ais_id in CLASS_OF_TYPE:
            mmsi = msg.mmsi
            if ais_id in POSITION_TYPES:
                self._position(msg, ais_id, mmsi, time_ms, raw, row)
            if ais_id in STATIC_TYPES:
                offset, width = SHIP_TYPE_FIELD[ais_id]
                ship_code = bv.get_num(offset, width, False) if offset + width <= len(bv) else None
                self._static(msg, ais_id, mmsi, ship_code, time_ms, raw, row)
        else:
            self._ignored[ais_id] += 1

    def _position(
        self,
        msg: Any,
        ais_id: int,
        mmsi: Any,
        time_ms: int | None,
        raw: str,
        row: MinuteCounts | None,
    ) -> None:
        if mmsi is None:
            self._reject(Reason.BAD_MMSI, raw, time_ms)
            return
        if ais_id == 27:
            sog = msg.speed
            cog = msg.course
            if sog == TYPE27_SOG_NOT_AVAILABLE:
                sog = None
            if cog == TYPE27_COG_NOT_AVAILABLE:
                cog = None
            reason, lat, lon, sog_f, cog_f, hdg_f, warnings = check_position(
                mmsi, msg.lat, msg.lon, sog, cog, None
            )
        else:
            reason, lat, lon, sog_f, cog_f, hdg_f, warnings = check_position(
                mmsi, msg.lat, msg.lon, msg.speed, msg.course, msg.heading
            )
        if reason is not None:
            self._reject(reason, raw, time_ms)
            return
        for why in warnings:  # the report is kept, the field is null: counted, not rejected
            self._warn(why, raw, time_ms)
        status = msg.status if ais_id != 18 and ais_id != 19 else None
        nav = -1 if status is None else int(status)
        ship_class = CLASS_OF_TYPE[ais_id]
        self._positions += 1
        if self.keep_records:
            self._records.append(
                (_position_record, (time_ms, mmsi, ais_id, lat, lon, sog_f, cog_f, hdg_f, nav, ship_class))
            )
        if time_ms is None:
            self._untimed += 1
            if not self.keep_records:
                self._reject(Reason.NO_TIME, raw, None)
            return
        assert row is not None  # a timed report has its minute's row
        row.positions += 1
        cols = self._p_cols
        cols.time_ms.append(time_ms)
        cols.mmsi.append(mmsi)
        cols.msg_type.append(ais_id)
        cols.lat.append(lat)
        cols.lon.append(lon)
        cols.sog_knots.append(sog_f)
        cols.cog_deg.append(cog_f)
        cols.heading_deg.append(hdg_f)
        cols.nav_status.append(nav)
        cols.ship_class.append(ship_class)

    def _static(
        self,
        msg: Any,
        ais_id: int,
        mmsi: Any,
        ship_code: int | None,
        time_ms: int | None,
        raw: str,
        row: MinuteCounts | None,
    ) -> None:
        if mmsi is None or not MMSI_MIN <= mmsi <= MMSI_MAX:
            if ais_id != 19:  # a type 19 with a bad MMSI was counted once, as a position
                self._reject(Reason.BAD_MMSI, raw, time_ms)
            return
        if ais_id == 24:
            known = self._type24.get(mmsi)
            if known is None:
                known = self._type24[mmsi] = _Type24Parts()
            if msg.partno == 0:
                known.name = (msg.shipname or "").strip() or None
            else:
                known.ship_type = _ship_type(ship_code)
                if hasattr(msg, "to_bow"):
                    known.to_bow_m = _dim(msg.to_bow)
                    known.to_stern_m = _dim(msg.to_stern)
                    known.to_port_m = _dim(msg.to_port)
                    known.to_starboard_m = _dim(msg.to_starboard)
            name, ship_type = known.name, known.ship_type
            bow, stern, port, stbd = known.to_bow_m, known.to_stern_m, known.to_port_m, known.to_starboard_m
        else:
            name = (msg.shipname or "").strip() or None
            ship_type = _ship_type(ship_code)
            bow, stern, port, stbd = (
                _dim(msg.to_bow),
                _dim(msg.to_stern),
                _dim(msg.to_port),
                _dim(msg.to_starboard),
            )
        length = bow + stern
        if not length > 0:
            length = _NAN
        ship_class = CLASS_OF_TYPE[ais_id]
        self._statics += 1
        if self.keep_records:
            self._records.append(
                (
                    _static_record,
                    (time_ms, mmsi, ais_id, ship_class, name, ship_type, bow, stern, port, stbd, length),
                )
            )
        if time_ms is None:
            self._untimed += 1
            if not self.keep_records:
                self._reject(Reason.NO_TIME, raw, None)
            return
        assert row is not None  # a timed report has its minute's row
        row.statics += 1
        self._s_cols.append(time_ms, mmsi, ais_id, ship_class, name, ship_type, bow, stern, port, stbd, length)

    # ------------------------------------------------------------------ fast path

    def _flush(self) -> None:
        """Decode the fast path's batch: slice it with numpy, pyais for what it leaves, then count and keep.

        Rejects, warnings and records come out in message order; a message's
        reject minute is the one :meth:`_reject` would have used when it came.
        """
        if self._pend:
            self._close_pend()
        n = self._queued
        if not n:
            return
        batch = _QueuedBatch(self._queue, self._chunks)
        self._queue = []
        self._queued = 0
        self._chunks = 0
        payload_of, raw_of, fills = batch.payload, batch.raw, batch.fills
        try:
            f = slice_flat(batch.buffer, batch.lengths, fills, batch.starts)
        except Exception:  # never expected (ASCII, non-empty payloads); pyais then decodes all of them
            log.exception("fast decoder: a batch of %d payloads left to pyais", n)
            f = slice_batch(["0" * 28] * n, [0] * n)
            f.fast[:] = False
        msg_type = f.msg_type
        # 0: sliced or taken from pyais; 1: decode error; 2: a type the index does not use
        outcome = np.zeros(n, dtype=np.int8)
        slow_names: dict[int, str | None] = {}
        has_dims = np.ones(n, dtype=bool)
        for i in np.flatnonzero(~f.fast).tolist():
            self._slow_fields(i, payload_of(i), int(fills[i]), f, outcome, slow_names, has_dims)

        ok = outcome == 0
        is_pos = ok & np.isin(msg_type, _POSITION_TYPE_LIST)
        is_static = ok & np.isin(msg_type, _STATIC_TYPE_LIST)
        t27 = msg_type == 27
        sog = np.where(t27 & (f.sog == TYPE27_SOG_NOT_AVAILABLE), np.nan, f.sog)
        cog = np.where(t27 & (f.cog == TYPE27_COG_NOT_AVAILABLE), np.nan, f.cog)
        heading = np.where(t27, np.nan, f.heading)
        reason, lat, lon, sog, cog, heading, cog_warn, hdg_warn = _check_positions(
            f.mmsi, f.lat, f.lon, sog, cog, heading
        )
        reason = np.where(is_pos, reason, 0)
        good = is_pos & (reason == 0)
        cog_warn &= good
        hdg_warn &= good
        timed = batch.timed
        time_ms = batch.time_ms
        times, whens = batch.times, batch.whens
        nav = np.where(np.isin(msg_type, (18, 19)), -1, f.status)

        # the timed positions, as columns
        keep = good & timed
        if keep.any():
            k_type = msg_type[keep]
            self._p_cols.chunks.append({
                "time_ms": time_ms[keep], "mmsi": f.mmsi[keep], "msg_type": k_type, "lat": lat[keep],
                "lon": lon[keep], "sog_knots": sog[keep], "cog_deg": cog[keep], "heading_deg": heading[keep],
                "nav_status": nav[keep], "ship_class": _CLASS_LETTER[np.isin(k_type, (18, 19)).astype(np.int8)],
            })  # fmt: skip
            minutes, counts = np.unique(time_ms[keep] // MINUTE_MS, return_counts=True)
            for key, count in zip(minutes.tolist(), counts.tolist(), strict=True):
                self._minute(key * MINUTE_MS).positions += count
        n_good = int(good.sum())
        self._positions += n_good
        self._untimed += int((good & ~timed).sum())

        # everything else goes message by message, in order: it is rare (rejects, warnings, statics,
        # untimed reports, other types) or asked for (records)
        # the plain statics (types 5 and 19 sliced here, a good MMSI, timed, no records asked for) go as columns
        plain = is_static & f.fast & (msg_type != 24) & (f.mmsi >= MMSI_MIN) & (f.mmsi <= MMSI_MAX) & timed
        events = ~good | cog_warn | hdg_warn | (is_static & ~plain) | ~timed
        if self.keep_records:
            events[:] = True
            plain[:] = False
        static_rows: list[tuple[int, tuple[Any, ...]]] = []
        mmsi_l = f.mmsi
        for i in np.flatnonzero(events).tolist():
            when = whens(i)
            out = outcome[i]
            if out == 1:
                self._reject_at(Reason.DECODE_ERROR, raw_of(i), when)
                continue
            ais_id = int(msg_type[i])
            if out == 2:
                self._ignored[ais_id] += 1
                continue
            mmsi = int(mmsi_l[i])
            if is_pos[i]:
                why = int(reason[i])
                if why:
                    self._reject_at(_REASON_OF_CODE[why], raw_of(i), when)
                else:
                    if cog_warn[i]:
                        self._warn_at(Reason.COG_OUT_OF_RANGE, raw_of(i), when)
                    if hdg_warn[i]:
                        self._warn_at(Reason.HEADING_OUT_OF_RANGE, raw_of(i), when)
                    if self.keep_records:
                        self._records.append((_position_record, (
                            times(i), mmsi, ais_id, float(lat[i]), float(lon[i]), float(sog[i]),
                            float(cog[i]), float(heading[i]), int(nav[i]), CLASS_OF_TYPE[ais_id],
                        )))  # fmt: skip
                    if not timed[i] and not self.keep_records:
                        self._reject_at(Reason.NO_TIME, raw_of(i), when)
            if is_static[i] and not plain[i]:
                row = self._fast_static(i, ais_id, mmsi, times(i), when, raw_of(i), f, slow_names, has_dims)
                if row is not None:
                    static_rows.append((i, row))
        if plain.any() or static_rows:
            self._static_chunk(np.flatnonzero(plain), static_rows, f, time_ms)

    def _static_chunk(
        self, plain: np.ndarray, rows: list[tuple[int, tuple[Any, ...]]], f: FastFields, time_ms: np.ndarray
    ) -> None:  # fmt: skip
        """The timed statics of a decoded batch as one column chunk, in message order.

        ``plain`` are the messages whose record comes from the sliced fields alone (what
        :meth:`_fast_static` gives them, counted here); ``rows`` the records :meth:`_fast_static` made
        of the others, with their message numbers.
        """
        msg_type = f.msg_type[plain]
        code = f.ship_code[plain]
        bow, stern = f.to_bow[plain], f.to_stern[plain]
        length = bow + stern
        columns: dict[str, np.ndarray] = {
            "time_ms": time_ms[plain], "mmsi": f.mmsi[plain], "msg_type": msg_type,
            "ship_class": _CLASS_LETTER[(msg_type == 19).astype(np.int8)],
            "name": np.array([*six_bit_names(f.name[plain]), None], dtype=object)[:-1],
            "ship_type": np.where(code == 0, _NAN, code.astype(np.float64)), "to_bow_m": bow, "to_stern_m": stern,
            "to_port_m": f.to_port[plain], "to_starboard_m": f.to_starboard[plain],
            "length_m": np.where(length > 0, length, _NAN),
        }  # fmt: skip
        if plain.size:
            self._statics += plain.size
            minutes, counts = np.unique(columns["time_ms"] // MINUTE_MS, return_counts=True)
            for key, count in zip(minutes.tolist(), counts.tolist(), strict=True):
                self._minute(key * MINUTE_MS).statics += count
        if rows:
            where = np.concatenate([plain, np.fromiter((i for i, _ in rows), dtype=np.int64, count=len(rows))])
            order = np.argsort(where, kind="stable")
            values = list(zip(*(row for _, row in rows), strict=True))
            for (name, dtype), extra in zip(STATIC_COLUMNS.items(), values, strict=True):
                more = np.array([*extra, None], dtype=object)[:-1] if dtype == "object" else np.asarray(extra)
                columns[name] = np.concatenate([columns[name].astype(more.dtype), more])[order]
        self._s_cols.chunks.append(columns)

    def _slow_fields(
        self, i: int, payload: str, fill: int, f: Any, outcome: np.ndarray,
        slow_names: dict[int, str | None], has_dims: np.ndarray,
    ) -> None:  # fmt: skip
        """Decode message ``i`` of a batch with pyais and write its fields where the sliced ones go."""
        try:
            bv = bit_vector(payload.encode("ascii"), fill)
            ais_id = _TYPE_OF_FIRST.get(payload[0])
            if ais_id is None:
                ais_id = bv.get(0, 6)
            msg: Any = MSG_CLASS[ais_id].from_vector(bv)
        except Exception:  # pyais raises many kinds on corrupt payloads
            outcome[i] = 1
            return
        f.msg_type[i] = ais_id
        if ais_id not in CLASS_OF_TYPE:
            outcome[i] = 2
            return
        mmsi = msg.mmsi
        f.mmsi[i] = -1 if mmsi is None else mmsi
        if ais_id in POSITION_TYPES:
            f.lat[i] = _float_or_nan(msg.lat)
            f.lon[i] = _float_or_nan(msg.lon)
            f.sog[i] = _float_or_nan(msg.speed)
            f.cog[i] = _float_or_nan(msg.course)
            if ais_id != 27:
                f.heading[i] = _float_or_nan(msg.heading)
            status = msg.status if ais_id != 18 and ais_id != 19 else None
            f.status[i] = -1 if status is None else int(status)
        if ais_id in STATIC_TYPES:
            offset, width = SHIP_TYPE_FIELD[ais_id]
            f.ship_code[i] = bv.get_num(offset, width, False) if offset + width <= len(bv) else 0
            if ais_id == 24:
                f.partno[i] = -1 if msg.partno is None else msg.partno
                has_dims[i] = hasattr(msg, "to_bow")
            if ais_id != 24 or msg.partno == 0:
                slow_names[i] = (msg.shipname or "").strip() or None
            if has_dims[i] and (ais_id != 24 or msg.partno != 0):
                f.to_bow[i] = _float_or_nan(msg.to_bow)
                f.to_stern[i] = _float_or_nan(msg.to_stern)
                f.to_port[i] = _float_or_nan(msg.to_port)
                f.to_starboard[i] = _float_or_nan(msg.to_starboard)

    def _fast_static(
        self, i: int, ais_id: int, mmsi: int, time_ms: int | None, when: int | None, raw: str, f: Any,
        slow_names: dict[int, str | None], has_dims: np.ndarray,
    ) -> tuple[Any, ...] | None:  # fmt: skip
        """:meth:`_static` on message ``i`` of a sliced batch: its timed record, for :meth:`_static_chunk`."""
        if not MMSI_MIN <= mmsi <= MMSI_MAX:
            if ais_id != 19:  # a type 19 with a bad MMSI was counted once, as a position
                self._reject_at(Reason.BAD_MMSI, raw, when)
            return None
        name = slow_names[i] if i in slow_names else six_bit_names(f.name[i : i + 1])[0]
        code = int(f.ship_code[i])
        ship_type = _NAN if code == 0 else float(code)
        if ais_id == 24:
            known = self._type24.get(mmsi)
            if known is None:
                known = self._type24[mmsi] = _Type24Parts()
            if f.partno[i] == 0:
                known.name = name
            else:
                known.ship_type = ship_type
                if has_dims[i]:
                    known.to_bow_m = float(f.to_bow[i])
                    known.to_stern_m = float(f.to_stern[i])
                    known.to_port_m = float(f.to_port[i])
                    known.to_starboard_m = float(f.to_starboard[i])
            name, ship_type = known.name, known.ship_type
            bow, stern, port, stbd = known.to_bow_m, known.to_stern_m, known.to_port_m, known.to_starboard_m
        else:
            bow, stern = float(f.to_bow[i]), float(f.to_stern[i])
            port, stbd = float(f.to_port[i]), float(f.to_starboard[i])
        length = bow + stern
        if not length > 0:
            length = _NAN
        ship_class = CLASS_OF_TYPE[ais_id]
        self._statics += 1
        if self.keep_records:
            self._records.append(
                (_static_record, (time_ms, mmsi, ais_id, ship_class, name, ship_type, bow, stern, port, stbd, length))
            )
        if time_ms is None:
            self._untimed += 1
            if not self.keep_records:
                self._reject_at(Reason.NO_TIME, raw, when)
            return None
        self._minute(time_ms).statics += 1
        return (time_ms, mmsi, ais_id, ship_class, name, ship_type, bow, stern, port, stbd, length)

    # ------------------------------------------------------------------ output

    def take_positions(self) -> pd.DataFrame:
        """Valid timed position reports since the last call (``POSITION_COLUMNS``)."""
        self._flush()
        frame = self._p_cols.frame()
        self._p_cols = _PositionColumns()
        return frame

    def take_statics(self) -> pd.DataFrame:
        """Timed static reports since the last call (``STATIC_COLUMNS``)."""
        self._flush()
        frame = self._s_cols.frame()
        self._s_cols = _StaticColumns()
        return frame

    def take_records(self) -> list[dict[str, Any]]:
        """Every record since the last call as a ``deci decode`` JSON object (needs ``records=True``)."""
        self._flush()
        if not self.keep_records:
            raise InputError(
                "take_records needs NmeaDecoder(records=True): records are not kept otherwise"
            )
        out = [make(*args) for make, args in self._records]
        self._records = []
        return out

    @property
    def stats(self) -> DecodeStats:
        """Counts so far (rejects are this decoder's, by reason)."""
        self._flush()
        return DecodeStats(
            lines=self._lines,
            time_lines=self._time_lines,
            fragments=self._fragments,
            messages=self._messages,
            positions=self._positions,
            statics=self._statics,
            duplicates=self._duplicates,
            untimed=self._untimed,
            ignored=dict(self._ignored),
            rejected={str(k): v for k, v in self._rejected.items()},
            warnings=dict(self._warned),
        )

    def take_minute_counts(self) -> dict[int, MinuteCounts]:
        """Counts per UTC minute of report time since the last call, by minute start (unix ms), in time order."""
        self._flush()
        rows = sorted(self._minutes.items())
        self._minutes = {}
        self._minute_key = None
        self._minute_row = MinuteCounts()
        return {k * MINUTE_MS: counts for k, counts in rows}

    def take_minute_stats(self) -> pd.DataFrame:
        """:meth:`take_minute_counts` as a frame (``MINUTE_STATS_COLUMNS``)."""
        counts = self.take_minute_counts()
        frame = pd.DataFrame(
            {
                "minute_ms": list(counts),
                "messages": [c.messages for c in counts.values()],
                "positions": [c.positions for c in counts.values()],
                "statics": [c.statics for c in counts.values()],
                "duplicates": [c.duplicates for c in counts.values()],
                "rejected": [c.rejected for c in counts.values()],
                "rejects_json": [c.rejects_json() for c in counts.values()],
            }
        )
        return frame.astype(MINUTE_STATS_COLUMNS)


def _ship_type(value: Any) -> float:
    if value is None:
        return _NAN
    v = int(value)
    return _NAN if v == 0 else float(v)


def _dim(value: Any) -> float:
    return _NAN if value is None else float(value)


def _float_or_nan(value: Any) -> float:
    return _NAN if value is None else float(value)


_POSITION_TYPE_LIST = sorted(POSITION_TYPES)
_STATIC_TYPE_LIST = sorted(STATIC_TYPES)
_CLASS_LETTER = np.array(["A", "B"], dtype=object)
_REASON_OF_CODE = {
    1: Reason.BAD_MMSI, 2: Reason.NO_POSITION, 3: Reason.LAT_OUT_OF_RANGE, 4: Reason.LON_OUT_OF_RANGE,
    5: Reason.SOG_OUT_OF_RANGE,
}  # fmt: skip


def _check_positions(
    mmsi: np.ndarray, lat: np.ndarray, lon: np.ndarray, sog: np.ndarray, cog: np.ndarray, heading: np.ndarray
) -> tuple[np.ndarray, ...]:
    """:func:`ingest.records.check_position` on arrays (None given as NaN, MMSI None as -1).

    Returns ``(reason code, lat, lon, sog, cog, heading, cog warning, heading warning)``: the
    code is 0 for a valid report, else a key of ``_REASON_OF_CODE`` (the first failing rule, in
    check_position's order); the values of valid reports have "not available" mapped to NaN.
    """
    with np.errstate(invalid="ignore"):
        code = np.zeros(mmsi.shape, dtype=np.int8)

        def mark(mask: np.ndarray, value: int) -> None:
            code[(code == 0) & mask] = value

        mark(~((mmsi >= MMSI_MIN) & (mmsi <= MMSI_MAX)), 1)
        mark(np.isnan(lat) | np.isnan(lon) | (lat == LAT_NOT_AVAILABLE) | (lon == LON_NOT_AVAILABLE), 2)
        mark(~((lat >= -90.0) & (lat <= 90.0)), 3)
        mark(~((lon >= -180.0) & (lon <= 180.0)), 4)
        sog = np.where(sog == SOG_NOT_AVAILABLE, np.nan, sog)
        mark(~np.isnan(sog) & ~((sog >= 0.0) & (sog < SOG_NOT_AVAILABLE)), 5)
        cog = np.where(cog == COG_NOT_AVAILABLE, np.nan, cog)
        cog_warn = ~np.isnan(cog) & ~((cog >= 0.0) & (cog < 360.0))
        cog = np.where(cog_warn, np.nan, cog)
        heading = np.where(heading == HEADING_NOT_AVAILABLE, np.nan, heading)
        hdg_warn = ~np.isnan(heading) & ~((heading >= 0.0) & (heading < 360.0))
        heading = np.where(hdg_warn, np.nan, heading)
    return code, lat, lon, sog, cog, heading, cog_warn, hdg_warn


def _frame(cols: list[list[Any]], columns: dict[str, str]) -> pd.DataFrame:
    data = {}
    for (name, dtype), values in zip(columns.items(), cols, strict=True):
        data[name] = (
            pd.Series(values, dtype=dtype) if dtype == "object" else np.asarray(values, dtype=dtype)
        )
    return pd.DataFrame(data)


def _chunk_frame(chunks: list[dict[str, np.ndarray]], columns: dict[str, str]) -> pd.DataFrame:
    """The fast path's column chunks as one frame of ``columns``."""
    data: dict[str, Any] = {}
    for name, dtype in columns.items():
        values = np.concatenate([c[name] for c in chunks])
        data[name] = pd.Series(values, dtype=dtype) if dtype == "object" else values.astype(dtype)
    return pd.DataFrame(data)


class _PositionColumns:
    """Buffers of the timed position records, one list per ``POSITION_COLUMNS`` column."""

    __slots__ = (
        "time_ms", "mmsi", "msg_type", "lat", "lon", "sog_knots", "cog_deg", "heading_deg",
        "nav_status", "ship_class", "chunks",
    )  # fmt: skip
    time_ms: list[int]
    mmsi: list[int]
    msg_type: list[int]
    lat: list[float]
    lon: list[float]
    sog_knots: list[float]
    cog_deg: list[float]
    heading_deg: list[float]
    nav_status: list[int]
    ship_class: list[str]

    def __init__(self) -> None:
        for name in self.__slots__[:-1]:
            setattr(self, name, [])
        self.chunks: list[dict[str, np.ndarray]] = []

    def frame(self) -> pd.DataFrame:
        lists = _frame([getattr(self, name) for name in POSITION_COLUMNS], POSITION_COLUMNS)
        if not self.chunks:
            return lists
        chunks = _chunk_frame(self.chunks, POSITION_COLUMNS)
        return chunks if lists.empty else pd.concat([lists, chunks], ignore_index=True)


class _StaticColumns:
    """Buffers of the timed static records, one list per ``STATIC_COLUMNS`` column."""

    __slots__ = (
        "time_ms", "mmsi", "msg_type", "ship_class", "name", "ship_type", "to_bow_m", "to_stern_m",
        "to_port_m", "to_starboard_m", "length_m", "chunks",
    )  # fmt: skip
    time_ms: list[int]
    mmsi: list[int]
    msg_type: list[int]
    ship_class: list[str]
    name: list[str | None]
    ship_type: list[float]
    to_bow_m: list[float]
    to_stern_m: list[float]
    to_port_m: list[float]
    to_starboard_m: list[float]
    length_m: list[float]

    def __init__(self) -> None:
        for name in self.__slots__[:-1]:
            setattr(self, name, [])
        self.chunks: list[dict[str, np.ndarray]] = []

    def append(self, time_ms: int, mmsi: int, msg_type: int, ship_class: str, name: str | None, ship_type: float,
               to_bow_m: float, to_stern_m: float, to_port_m: float, to_starboard_m: float, length_m: float) -> None:
        """One timed static record (the pyais path and the fast path's per-message statics)."""
        self.time_ms.append(time_ms)
        self.mmsi.append(mmsi)
        self.msg_type.append(msg_type)
        self.ship_class.append(ship_class)
        self.name.append(name)
        self.ship_type.append(ship_type)
        self.to_bow_m.append(to_bow_m)
        self.to_stern_m.append(to_stern_m)
        self.to_port_m.append(to_port_m)
        self.to_starboard_m.append(to_starboard_m)
        self.length_m.append(length_m)

    def frame(self) -> pd.DataFrame:
        lists = _frame([getattr(self, name) for name in STATIC_COLUMNS], STATIC_COLUMNS)
        if not self.chunks:
            return lists
        chunks = _chunk_frame(self.chunks, STATIC_COLUMNS)
        return chunks if lists.empty else pd.concat([lists, chunks], ignore_index=True)


class _Type24Parts:
    """What the type 24 parts of one MMSI gave so far (part A: name; part B: type, dimensions)."""

    __slots__ = ("name", "ship_type", "to_bow_m", "to_stern_m", "to_port_m", "to_starboard_m")

    def __init__(self) -> None:
        self.name: str | None = None
        self.ship_type = _NAN
        self.to_bow_m = _NAN
        self.to_stern_m = _NAN
        self.to_port_m = _NAN
        self.to_starboard_m = _NAN


def _position_record(
    time_ms: int | None, mmsi: int, msg_type: int, lat: float, lon: float, sog: float, cog: float,
    heading: float, nav: int, ship_class: str,
) -> dict[str, Any]:  # fmt: skip
    """A position as a ``deci decode`` JSON object.

    Positions and statics have the same keys in the same order (the other kind's are null):

    >>> pos = _position_record(0, 211000001, 1, 38.0, 15.6, _NAN, _NAN, _NAN, -1, "A")
    >>> st = _static_record(0, 211000001, 5, "A", None, _NAN, 10.0, 5.0, 2.0, 2.0, 15.0)
    >>> list(pos) == list(st)
    True
    """
    return {
        "kind": "position", "mmsi": mmsi, "msg_type": msg_type, "time": _iso(time_ms),
        "lat": lat, "lon": lon, "sog_knots": _num(sog), "cog_deg": _num(cog), "heading_deg": _num(heading),
        "nav_status": None if nav < 0 else nav, "ship_class": ship_class,
        "name": None, "ship_type": None, "to_bow_m": None, "to_stern_m": None, "to_port_m": None,
        "to_starboard_m": None, "length_m": None,
    }  # fmt: skip


def _static_record(
    time_ms: int | None, mmsi: int, msg_type: int, ship_class: str, name: str | None, ship_type: float,
    bow: float, stern: float, port: float, stbd: float, length: float,
) -> dict[str, Any]:  # fmt: skip
    """A static report as a ``deci decode`` JSON object (the keys of :func:`_position_record`)."""
    return {
        "kind": "static", "mmsi": mmsi, "msg_type": msg_type, "time": _iso(time_ms),
        "lat": None, "lon": None, "sog_knots": None, "cog_deg": None, "heading_deg": None,
        "nav_status": None, "ship_class": ship_class, "name": name,
        "ship_type": None if ship_type != ship_type else int(ship_type),
        "to_bow_m": _num(bow), "to_stern_m": _num(stern), "to_port_m": _num(port), "to_starboard_m": _num(stbd),
        "length_m": _num(length),
    }  # fmt: skip


def record_to_json(record: dict[str, Any]) -> str:
    """One ``deci decode`` output line (no NaN: unknowns are already null)."""
    return json.dumps(record, separators=(",", ":"), allow_nan=False)


# ---------------------------------------------------------------------- files


def iter_lines(path: str | Path) -> Iterator[str]:
    """Lines of a file (``.gz``, ``.bz2``, ``.xz``, ``.zip`` opened transparently), a directory
    (its files in name order, recursively, hidden ones left out) or ``-`` (stdin).

    The rules are :mod:`ingest.files`': bytes that are not UTF-8 become U+FFFD,
    so such a line is rejected, not raised. Raises :class:`SourceError` when a
    path cannot be opened or a compressed file (or zip member) is damaged; the
    lines before the damage were yielded.
    """
    if str(path) == "-":
        yield from files.text_lines(sys.stdin.buffer)
        return
    for f in files.list_files(path):
        yield from files.iter_text(f)


def batches(lines: Iterable[str], size: int = 4096) -> Iterator[list[str]]:
    """``lines`` in lists of ``size`` (the last one shorter) for :meth:`NmeaDecoder.feed_lines`.

    When reading ``lines`` raises (a damaged file), the lines read before are yielded first and the
    error is raised at the next step, as a line-by-line reader would have fed them.
    """
    batch: list[str] = []
    try:
        for line in lines:
            batch.append(line)
            if len(batch) >= size:
                yield batch
                batch = []
    except Exception:
        if batch:
            yield batch
        raise
    if batch:
        yield batch


@dataclass
class DecodeResult:
    """What :func:`decode_paths` returns."""

    positions: pd.DataFrame
    statics: pd.DataFrame
    records: list[dict[str, Any]]
    stats: DecodeStats
    minute_stats: pd.DataFrame


def decode_paths(paths: Iterable[str | Path], **kw: Any) -> DecodeResult:
    """Decode files in the given order (directories in name order) into frames, records and counts.

    Keyword arguments go to :class:`NmeaDecoder` (``records`` defaults to True here).
    """
    kw.setdefault("records", True)
    decoder = NmeaDecoder(**kw)
    for path in paths:
        for batch in batches(iter_lines(path)):
            decoder.feed_lines(batch)
    decoder.finish()
    return DecodeResult(
        positions=decoder.take_positions(),
        statics=decoder.take_statics(),
        records=decoder.take_records() if decoder.keep_records else [],
        stats=decoder.stats,
        minute_stats=decoder.take_minute_stats(),
    )
