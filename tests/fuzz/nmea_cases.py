"""Malformed and adversarial NMEA input: streams of lines for the decoder, and whole log files.

A stream starts from valid messages of :mod:`tests.fuzz.corpus` and is
damaged at two levels:

* messages: fragments reordered, duplicated, dropped, renumbered (wrong counts
  and numbers, huge counts), moved to another sequence id, channel or
  talker, and several multipart messages interleaved;
* lines: bit flips, truncation, insertions and deletions (checksum fixed
  afterwards or not), broken checksums, comma fields replaced, tag blocks
  with broken fields, escapes and unicode, leading epochs out of range,
  ``$PGHP`` variants, USCG/AISHub trailers, NUL bytes, CR characters, very
  long lines, and lines that are not NMEA at all.

:func:`nmea_file_case` writes such a stream as a log file (CR, LF or CRLF
line ends, a BOM, non-ASCII bytes), plain or ``.gz``/``.bz2``/``.zip``,
sometimes with the compressed bytes corrupted.
"""

from __future__ import annotations

import base64
import re
from dataclasses import dataclass, field
from typing import Any

from tests.fuzz import corpus
from tests.fuzz.draw import Draw
from tests.fuzz.export_cases import compress, corrupt_bytes

TALKERS = ("AI", "AB", "BS", "SA", "--", "GP", "A", "AIX", "")
CHANNELS = ("A", "B", "", "1", "2", "AB", "\u00e9")
EPOCHS = (
    "1700000000", "1700000000.5", "1700000000123", "0", "-1", "-1700000000", "nan", "inf", "-inf",
    "1e400", "1e18", "99999999999999999999", "253402300800", "253402300799999", "253402300800000",
    "1.7e9", "0x10", "1_700_000_000", "\u0661\u0667\u0660\u0660", "00001700000000",
)
TAG_FIELDS = (
    "c:1700000000", "c:1700000000123", "c:-5", "c:nan", "c:inf", "c:1e999", "c:", "c:abc", "c:253402300800",
    "s:station", "s:", "s:\u00e9t\u00e9", "s:a\\b", "s:a*b", "s:a,b", ":x", "x", "g:1-2-1234", "1G2:1234",
    "n:12", "d:dest", "t:text \\ with", "r:1", "i:\x00", "c:1700000000,c:1800000000", "c:1.7e9",
    "c:\u0661\u0667", "c:0001700000000",
)
TRAILERS = (
    ",s1234,d-100,T12.3,x1,1357134218", ",1357134218", ",1357134218000", ",99999999999999", "\\x0d\\x0a",
    "\r", "\x00", ",", ",\u00e9", ",-1357134218", ",0000000000", ",1e10", " junk", "*00",
)
PGHP_FIELDS = (
    "2023,11,14,22,13,20,0", "2023,2,29,0,0,0,0", "2024,2,29,23,59,59,999", "0,1,1,0,0,0,0",
    "1,1,1,0,0,0,0", "9999,12,31,23,59,59,999", "10000,1,1,0,0,0,0", "2023,13,1,0,0,0,0",
    "2023,1,1,24,0,0,0", "2023,1,1,0,0,60,0", "2023,1,1,0,0,0,1000", "2023,1,1,0,0,0,-1",
    "2023,1,1", "", "a,b,c,d,e,f,g", "2023,1,1,0,0,0,0,,,219,219,,1", "99999999999999999999,1,1,0,0,0,0",
    "2023,\u0661,1,0,0,0,0", " 2023,1,1,0,0,0,0",
)
NOT_NMEA = (
    "$GPRMC,213950.00,A,5250.8262,N,00541.3190,E,0.0,,070420,,,A*79", "$PFOO,INVALID", "# comment",
    "12345", "!", "$", "\\", "*", "!*", "!AIVDM", "!AIVDM*", "!AIVDM,*00", ",,,,,,", "\x00\x00",
    "\ufeff!AIVDM,1,1,,A,13cc>0?P0j12H30EMB`3Q2h1P000,0*15", "\u00e9\u00e9\u00e9",
)


@dataclass
class NmeaCase:
    """Lines for one decoder, the receive time passed with each, and the decoder's options."""

    lines: list[str]
    receive_ms: list[int | None]
    options: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"lines": self.lines, "receive_ms": self.receive_ms, "options": self.options}

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> NmeaCase:
        return cls(list(obj["lines"]), list(obj["receive_ms"]), dict(obj.get("options", {})))


def _fix_checksum(line: str) -> str:
    """Recompute the checksum of the sentence part (after any tag block), keeping the text after it."""
    start = line.find("!")
    if start < 0:
        start = line.find("$")
    star = line.find("*", start + 1)
    if start < 0 or star < 0:
        return line
    body = line[start + 1 : star]
    rest = line[star + 3 :]
    return f"{line[: start + 1]}{body}*{corpus.checksum(body) & 0xFF:02X}{rest}"


def _tag_block(d: Draw) -> str:
    items = [d.choice(TAG_FIELDS) for _ in range(d.int(0, 3))]
    if d.chance(0.1):
        items.append(d.text(12))
    body = ",".join(items)
    how = d.int(0, 9)
    if how == 0:
        return f"\\{body}\\"  # no checksum
    if how == 1:
        return f"\\{body}*{d.int(0, 255):02X}\\"  # a checksum that rarely holds
    if how == 2:
        return f"\\{body}*{corpus.checksum(body) & 0xFF:02x}\\"  # lower-case hex
    if how == 3:
        return f"\\{body}*{corpus.checksum(body) & 0xFF:02X}"  # not closed
    if how == 4:
        return f"\\{body}*{corpus.checksum(body) & 0xFF:X}\\"  # one hex digit at times
    return f"\\{body}*{corpus.checksum(body) & 0xFF:02X}\\"


def _pghp(d: Draw) -> str:
    body = "PGHP,1," + d.choice(PGHP_FIELDS)
    if d.chance(0.1):
        body = "PGHP," + d.choice(("0", "2", "", "1 ")) + "," + d.choice(PGHP_FIELDS)
    if d.chance(0.15):
        return f"${body}*{d.int(0, 255):02X}"
    if d.chance(0.05):
        return f"${body}"
    return f"${body}*{corpus.checksum(body) & 0xFF:02X}"


def _set_field(line: str, index: int, value: str) -> str:
    start = line.find("!")
    star = line.rfind("*")
    if start < 0 or star < start:
        return line
    fields = line[start + 1 : star].split(",")
    if index < len(fields):
        fields[index] = value
    return line[: start + 1] + ",".join(fields) + line[star:]


def mutate_line(d: Draw, line: str) -> str:
    """One line with a few edits (each line-level damage the module docstring lists)."""
    for _ in range(d.int(1, 3)):
        op = d.int(0, 15)
        n = len(line)
        if op == 0 and n:  # bit flip (may leave ASCII)
            i = d.int(0, n - 1)
            line = line[:i] + chr(ord(line[i]) ^ (1 << d.int(0, 7))) + line[i + 1 :]
        elif op == 1:  # truncation
            line = line[: d.int(0, n)]
        elif op == 2:  # insertion
            i = d.int(0, n)
            line = line[:i] + d.text(6) + line[i:]
        elif op == 3 and n:  # deletion
            i = d.int(0, n - 1)
            line = line[:i] + line[i + d.int(1, 8) :]
        elif op == 4:  # checksum recomputed after the other edits: the damage reaches the parser
            line = _fix_checksum(line)
        elif op == 5:  # checksum broken: wrong, one digit, not hex, missing
            star = line.rfind("*")
            if star >= 0:
                line = line[:star] + d.choice(("*00", "*0", "*GG", "", "**", "*0A0", "*\u00e9\u00e9"))
        elif op == 6:  # one comma field replaced (count, number, sequence, channel, payload, fill)
            idx = d.int(0, 6)
            value = d.choice(("0", "1", "2", "9", "10", "99", "1000000", "-1", "", " 1", "a", "\u0661",
                              "6", "7", "A", "B", "0" * 100, "w" * 30, "@@@@", "~~", "\x00"))
            line = _set_field(line, idx, value)
            if d.chance(0.7):
                line = _fix_checksum(line)
        elif op == 7:  # a tag block in front (replacing any)
            bare = line[line.find("\\", 1) + 1 :] if line.startswith("\\") else line
            line = _tag_block(d) + bare
        elif op == 8:  # a leading epoch
            line = d.choice(EPOCHS) + d.choice((" ", "\t", "  ", "")) + line
        elif op == 9:  # a trailer after the checksum
            line = line + d.choice(TRAILERS)
        elif op == 10:  # NUL bytes
            i = d.int(0, n)
            line = line[:i] + "\x00" * d.int(1, 3) + line[i:]
        elif op == 11:  # CR inside or at the end (CR-only line ends read as one line)
            i = d.choice((n, d.int(0, n)))
            line = line[:i] + "\r" + line[i:]
        elif op == 12 and d.chance(0.2):  # extremely long line
            star = line.rfind("*")
            k = d.int(1_000, 60_000)
            line = line[: max(star, 0)] + "0" * k + line[max(star, 0) :]
            if d.chance(0.5):
                line = _fix_checksum(line)
        elif op == 13:  # the sentence replaced by something that is not AIS
            line = d.choice(NOT_NMEA)
        elif op == 14:  # arbitrary text
            line = d.text(40)
        elif op == 15:  # a talker or sentence kind changed
            line = _retalk(line, d.choice(TALKERS), d.choice(("VDM", "VDO", "VDX", "vdm", "VD", "VDMM")))
            if d.chance(0.8):
                line = _fix_checksum(line)
    return line.replace("\n", "")


def _retalk(line: str, talker: str, kind: str) -> str:
    start = line.find("!")
    comma = line.find(",", start + 1)
    if start < 0 or comma < 0:
        return line
    return line[: start + 1] + talker + kind + line[comma:]


def _renumber(d: Draw, frags: list[str]) -> list[str]:
    """Wrong fragment counts or numbers, another sequence id, channel or talker."""
    op = d.int(0, 5)
    out = list(frags)
    if op == 0:  # count changed on one or all fragments (also huge, also beyond one digit)
        count = d.choice(("1", "2", "3", "5", "9", "10", "99", "1000000", "0"))
        for k in range(len(out)):
            if k == 0 or d.chance(0.7):
                out[k] = _fix_checksum(_set_field(out[k], 1, count))
    elif op == 1:  # numbers changed
        k = d.int(0, len(out) - 1)
        out[k] = _fix_checksum(_set_field(out[k], 2, d.choice(("0", "1", "2", "3", "9", "10"))))
    elif op == 2:  # sequence id changed on some fragments
        seq = d.choice(("0", "1", "9", "", "x"))
        for k in range(len(out)):
            if d.chance(0.5):
                out[k] = _fix_checksum(_set_field(out[k], 3, seq))
    elif op == 3:  # channel changed on some fragments
        ch = d.choice(CHANNELS)
        for k in range(len(out)):
            if d.chance(0.5):
                out[k] = _fix_checksum(_set_field(out[k], 4, ch))
    elif op == 4:  # talker changed on some fragments
        talker = d.choice(TALKERS)
        for k in range(len(out)):
            if d.chance(0.5):
                out[k] = _fix_checksum(_retalk(out[k], talker, "VDM"))
    else:  # a single-sentence message claiming to be the start of a 9-part one
        out = [_fix_checksum(_set_field(out[0], 1, "9"))]
    return out


def _reorder(d: Draw, frags: list[str]) -> list[str]:
    op = d.int(0, 3)
    out = list(frags)
    if op == 0 and len(out) > 1:  # out of order
        out.reverse()
    elif op == 1:  # a fragment twice
        k = d.int(0, len(out) - 1)
        out.insert(d.int(0, len(out)), out[k])
    elif op == 2 and len(out) > 1:  # one missing
        del out[d.int(0, len(out) - 1)]
    elif op == 3:  # the whole message twice (a duplicate or a repeat)
        out = out + out
    return out


def _interleave(d: Draw, groups: list[list[str]]) -> list[str]:
    """Merge the groups keeping each one's own order (fragments of messages on different keys interleaved)."""
    queues = [list(g) for g in groups if g]
    out: list[str] = []
    while queues:
        k = d.int(0, len(queues) - 1)
        out.append(queues[k].pop(0))
        if not queues[k]:
            queues.pop(k)
    return out


def _message(d: Draw) -> list[str]:
    if d.chance(0.35):
        return list(d.choice(corpus.multipart_messages()).sentences)
    return list(d.choice(corpus.messages()).sentences)


def nmea_case(d: Draw) -> NmeaCase:
    """A short stream of damaged NMEA lines, with receive times and decoder options."""
    groups: list[list[str]] = []
    for _ in range(d.int(1, 6)):
        frags = _message(d)
        if d.chance(0.3):
            frags = _renumber(d, frags)
        if d.chance(0.3):
            frags = _reorder(d, frags)
        groups.append(frags)
    lines = _interleave(d, groups) if d.chance(0.5) else [s for g in groups for s in g]
    t_s = 1_700_000_000 + d.int(0, 900)
    out: list[str] = []
    for line in lines:
        if d.chance(0.4):  # a valid tag block with a time that moves forward, jumps or goes back
            t_s += d.choice((0, 0, 1, 2, 15, 600, -5, -3600))
            body = f"s:fuzz,c:{t_s}" if d.chance(0.5) else f"c:{t_s}"
            line = f"\\{body}*{corpus.checksum(body):02X}\\{line}"
        if d.chance(0.6):
            line = mutate_line(d, line)
        if d.chance(0.08):
            out.append(_pghp(d))
        out.append(line)
        if d.chance(0.05):
            out.append(d.choice(("", " ", "\r", "\t", "\x00")))
    receive: list[int | None] = []
    rt = corpus.START_MS + d.int(0, 900_000)
    live = d.chance(0.4)
    for _ in out:
        rt += d.choice((0, 10, 1000, 20_000))
        receive.append(rt if live and d.chance(0.9) else None)
    options = {
        "records": d.chance(0.5),
        "trailing_epoch": d.chance(0.3),
        "dedup_window_s": d.choice((0.0, 1.0, 10.0, 3600.0)),
        "fragment_expiry_s": d.choice((0.001, 1.0, 10.0, 1e6)),
    }
    return NmeaCase(out, receive, options)


# ---------------------------------------------------------------------- whole files


@dataclass
class FileCase:
    """Bytes of a file, the suffix it is written with, and how it was made (for the report)."""

    suffix: str
    data: bytes
    expected_lines: int | None = None
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"suffix": self.suffix, "data_b64": base64.b64encode(self.data).decode("ascii"),
                "expected_lines": self.expected_lines, "note": self.note}

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> FileCase:
        return cls(obj["suffix"], base64.b64decode(obj["data_b64"]), obj.get("expected_lines"),
                   obj.get("note", ""))


def count_lines(data: bytes) -> int:
    """Lines of a text file read with universal newlines (CR, LF, CRLF), counted on the bytes."""
    pieces = re.split(rb"\r\n|\r|\n", data)
    return len(pieces) - (1 if pieces and pieces[-1] == b"" else 0)


def nmea_file_case(d: Draw) -> FileCase:
    """A log file of a damaged stream: line ends, BOM, encodings; compressed and maybe corrupted."""
    case = nmea_case(d)
    end = d.choice(("\n", "\r\n", "\r", "\n\r"))
    text = end.join(case.lines) + (end if d.chance(0.7) else "")
    encoding = d.choice(("ascii", "utf-8", "utf-8", "latin-1", "utf-16"))
    data = text.encode(encoding if encoding != "ascii" else "utf-8", errors="replace")
    if d.chance(0.1):
        data = b"\xef\xbb\xbf" + data
    if d.chance(0.1):
        i = d.int(0, len(data))
        data = data[:i] + bytes([d.int(0x80, 0xFF)]) + data[i:]
    suffix = d.choice((".nmea", ".txt", ".gz", ".bz2", ".zip"))
    note = f"nmea end={end!r} enc={encoding}"
    expected: int | None = count_lines(data)
    if suffix in (".gz", ".bz2", ".zip"):
        data = compress(data, suffix, member="log.nmea")
        if d.chance(0.5):
            data = corrupt_bytes(d, data)
            note += " corrupted"
            expected = None
    return FileCase(suffix, data, expected, note)
