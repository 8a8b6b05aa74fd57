"""The compiled bit slicer of :mod:`ingest.fastdecode` (numba, optional).

One pass over each payload of a batch, in registers: the same fields, masks and
scalings as :func:`ingest.fastdecode.slice_flat` (the numpy reference, used
when numba is missing), written into arrays the caller allocates. Only integer
shifts, masks and the same integer-then-one-division scalings are used
(``((10 * v + 3) // 6) / 1e6`` with Python's floor division, ``v / 10.0``), so
every field is the same bits as the reference's; the tests compare both on
random payloads of every type and length.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["slice_into"]


@numba.njit(cache=True, nogil=True, inline="always")  # type: ignore[untyped-decorator,unused-ignore]
def _bits(values: np.ndarray, offset: int, width: int) -> int:
    """Bits ``[offset, offset + width)`` of a row of six-bit values (0 past its end), unsigned."""
    first = offset // 6
    last = (offset + width - 1) // 6
    value = 0
    for c in range(first, last + 1):
        value = (value << 6) | values[c]
    return (value >> (6 * (last + 1) - (offset + width))) & ((1 << width) - 1)


@numba.njit(cache=True, nogil=True, inline="always")  # type: ignore[untyped-decorator,unused-ignore]
def _signed(value: int, width: int) -> int:
    return value - ((value >> (width - 1)) << width)


@numba.njit(cache=True, nogil=True, inline="always")  # type: ignore[untyped-decorator,unused-ignore]
def _name_into(values: np.ndarray, offset: int, sixbit: np.ndarray, name: np.ndarray, i: int) -> None:
    """Twenty six-bit characters at ``offset`` as ASCII into ``name[i]``."""
    for k in range(20):
        name[i, k] = sixbit[_bits(values, offset + 6 * k, 6)]


@numba.njit(cache=True, nogil=True, inline="always")  # type: ignore[untyped-decorator,unused-ignore]
def _ship_into(
    values: np.ndarray, ship_at: int, dims_at: int, i: int, ship_code: np.ndarray, to_bow: np.ndarray,
    to_stern: np.ndarray, to_port: np.ndarray, to_starboard: np.ndarray,
) -> None:  # fmt: skip
    """The ship type at ``ship_at`` and the four dimensions (9, 9, 6, 6 bits) at ``dims_at`` of row ``i``."""
    ship_code[i] = _bits(values, ship_at, 8)
    to_bow[i] = _bits(values, dims_at, 9)
    to_stern[i] = _bits(values, dims_at + 9, 9)
    to_port[i] = _bits(values, dims_at + 18, 6)
    to_starboard[i] = _bits(values, dims_at + 24, 6)


@numba.njit(cache=True, nogil=True)  # type: ignore[untyped-decorator,unused-ignore]
def slice_into(
    flat: np.ndarray, starts: np.ndarray, lengths: np.ndarray, fills: np.ndarray, armour: np.ndarray,
    sixbit: np.ndarray, msg_type: np.ndarray, fast: np.ndarray, mmsi: np.ndarray, status: np.ndarray,
    lat: np.ndarray, lon: np.ndarray, sog: np.ndarray, cog: np.ndarray, heading: np.ndarray,
    partno: np.ndarray, ship_code: np.ndarray, to_bow: np.ndarray, to_stern: np.ndarray,
    to_port: np.ndarray, to_starboard: np.ndarray, name: np.ndarray,
) -> None:  # fmt: skip
    """Slice every payload ``i`` (``flat[starts[i] : starts[i] + lengths[i]]``) into the output arrays.

    The outputs come filled with the reference's defaults (NaN, -1 for
    ``status``, 0 for ``ship_code`` and ``name``, False for ``fast``); the
    fields a payload's type does not have are left as they are.
    """
    values = np.zeros(72, dtype=np.int64)
    for i in range(starts.size):
        size = lengths[i]
        width = min(size, 72)
        start = starts[i]
        for c in range(width):
            values[c] = armour[flat[start + c]]
        for c in range(width, 72):
            values[c] = 0
        bits = 6 * size - fills[i]
        kind = values[0] if bits >= 6 else -1
        msg_type[i] = kind
        who = _bits(values, 8, 30)
        mmsi[i] = who
        part = _bits(values, 38, 2)
        partno[i] = part
        if (kind == 1 or kind == 2 or kind == 3) and bits >= 168:
            fast[i] = True
            status[i] = _bits(values, 38, 4)
            sog[i] = _bits(values, 50, 10) / 10.0
            lon[i] = ((10 * _signed(_bits(values, 61, 28), 28) + 3) // 6) / 1e6
            lat[i] = ((10 * _signed(_bits(values, 89, 27), 27) + 3) // 6) / 1e6
            cog[i] = _bits(values, 116, 12) / 10.0
            heading[i] = float(_bits(values, 128, 9))
        elif (kind == 18 and bits >= 168) or (kind == 19 and bits >= 312):
            fast[i] = True
            sog[i] = _bits(values, 46, 10) / 10.0
            lon[i] = ((10 * _signed(_bits(values, 57, 28), 28) + 3) // 6) / 1e6
            lat[i] = ((10 * _signed(_bits(values, 85, 27), 27) + 3) // 6) / 1e6
            cog[i] = _bits(values, 112, 12) / 10.0
            heading[i] = float(_bits(values, 124, 9))
            if kind == 19:
                _name_into(values, 143, sixbit, name, i)
                _ship_into(values, 263, 271, i, ship_code, to_bow, to_stern, to_port, to_starboard)
        elif kind == 27 and bits >= 96:
            fast[i] = True
            status[i] = _bits(values, 40, 4)
            lon[i] = ((10000 * _signed(_bits(values, 44, 18), 18) + 3) // 6) / 1e6
            lat[i] = ((10000 * _signed(_bits(values, 62, 17), 17) + 3) // 6) / 1e6
            sog[i] = float(_bits(values, 79, 6))
            cog[i] = float(_bits(values, 85, 9))
        elif kind == 5 and bits >= 424:
            fast[i] = True
            _name_into(values, 112, sixbit, name, i)
            _ship_into(values, 232, 240, i, ship_code, to_bow, to_stern, to_port, to_starboard)
        elif kind == 24 and part == 0 and bits >= 160:
            fast[i] = True
            _name_into(values, 40, sixbit, name, i)
        elif kind == 24 and part == 1 and bits >= 168 and not (980_000_000 <= who <= 989_999_999):
            fast[i] = True
            _ship_into(values, 40, 132, i, ship_code, to_bow, to_stern, to_port, to_starboard)


@numba.njit(cache=True, nogil=True)  # type: ignore[untyped-decorator,unused-ignore]
def frame_sentences(
    buf: np.ndarray, cx: np.ndarray, sentence: np.ndarray, ends: np.ndarray, hex_upper: np.ndarray,
    hex_lower: np.ndarray, ok: np.ndarray, fields: np.ndarray,
) -> None:  # fmt: skip
    """The sentence checks of :func:`ingest.nmea._simple_lines` for each line, one pass over its bytes.

    A line whose ``sentence`` offset (its ``!``) lies before its end is a candidate:
    ``!xxVDM``/``!xxVDO``, six commas before the first ``*`` of the line, a
    one-character fragment count and number, a non-empty payload, a fill of 0-5
    right before the ``*``, two hex digits of one case after it and at least one
    byte after those (the reference's ``star + 2 < end``), and the XOR of the
    bytes between ``!`` and ``*`` equal to the two digits. ``ok[i]`` says whether line
    ``i`` passed; ``fields[i]`` holds the offsets of its six commas (``c0``
    to ``c5``) and its fill. Bytes are read as the reference reads them, past
    the buffer's end as its last byte.
    """
    size = buf.size
    last = size - 1
    for i in range(sentence.size):
        s0 = sentence[i]
        e0 = ends[i]
        ok[i] = False
        if s0 >= e0 or buf[min(s0, last)] != 33:
            continue
        commas = 0
        star = -1
        for j in range(s0, e0):
            b = buf[j]
            if b == 42:
                star = j
                break
            if b == 44:
                if commas < 6:
                    fields[i, commas] = j
                commas += 1
        if star < 0 or not star + 2 < e0 or commas != 6:
            continue
        c0, c1, c2 = fields[i, 0], fields[i, 1], fields[i, 2]
        c4, c5 = fields[i, 4], fields[i, 5]
        if c0 != s0 + 6:
            continue
        if buf[min(s0 + 3, last)] != 86 or buf[min(s0 + 4, last)] != 68:
            continue
        m = buf[min(s0 + 5, last)]
        if m != 77 and m != 79:
            continue
        if c1 != c0 + 2 or c2 != c1 + 2 or not c5 > c4 + 1:
            continue
        fill = np.int64(buf[min(c5 + 1, last)]) - 48
        if star != c5 + 2 or fill < 0 or fill > 5:
            continue
        h1 = buf[min(star + 1, last)]
        h2 = buf[min(star + 2, last)]
        if hex_upper[h1] >= 0 and hex_upper[h2] >= 0:
            want = hex_upper[h1] * 16 + hex_upper[h2]
        elif hex_lower[h1] >= 0 and hex_lower[h2] >= 0:
            want = hex_lower[h1] * 16 + hex_lower[h2]
        else:
            continue
        if want != (cx[max(star - 1, 0)] ^ cx[min(s0, last)]):
            continue
        fields[i, 6] = fill
        ok[i] = True


@numba.njit(cache=True, nogil=True)  # type: ignore[untyped-decorator,unused-ignore]
def tag_blocks(
    buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, rows: np.ndarray, close: np.ndarray, repeat: np.ndarray
) -> None:  # fmt: skip
    """The tag blocks of the lines ``rows`` (each starts with a backslash), for :func:`ingest.nmea._simple_lines`.

    ``close[k]`` is the offset of the first backslash after the opening one
    within the line (``buf.size`` when there is none); ``repeat[k]`` says
    whether the block's inside has the same bytes as the inside of the last
    line before it with a closed block, so its time need not be parsed again.
    """
    size = buf.size
    prev_a = -1
    prev_n = -1
    for k in range(rows.size):
        i = rows[k]
        a = starts[i] + 1
        end = ends[i]
        close[k] = size
        repeat[k] = False
        for j in range(a, end):
            if buf[j] == 92:
                close[k] = j
                break
        if close[k] == size:
            continue
        n = close[k] - a
        if n == prev_n:
            same = True
            for j in range(n):
                if buf[a + j] != buf[prev_a + j]:
                    same = False
                    break
            repeat[k] = same
        prev_a = a
        prev_n = n
