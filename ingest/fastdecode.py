"""Columnar bit slicing of AIS payloads: the fast path of :class:`ingest.nmea.NmeaDecoder`.

A batch of armoured payloads (the complete messages of a feed chunk, after
framing, reassembly and duplicates) is de-armoured with one table lookup and
cut into fields with integer shifts, for the message types the index uses:
positions 1, 2, 3, 18, 19, 27 and statics 5, 19, 24; in one compiled pass per
payload (:mod:`ingest.fastdecode_numba`) when numba is installed, else with
numpy arrays (:func:`slice_flat_numpy`, the reference; both the same bits). The
values are those of pyais (the reference path, ``ingest.decoder = "pyais"``),
scaled with pyais's own integer formulas:

* lat/lon (1/10,000 min): ``((10 * v + 3) // 6) / 1e6`` degrees, pyais's
  ``to_lat_lon`` (the correctly rounded ``round(v / 600000, 6)``);
* type 27 lat/lon (1/10 min): ``((10000 * v + 3) // 6) / 1e6`` (``to_lat_lon_600``);
* SOG and COG in tenths: ``v / 10.0`` (``to_speed``, ``to_10th``); type 27
  sends whole knots and degrees, taken as they are;
* six-bit text: ``chr(v + 64)`` below 32, else ``chr(v)``, trailing ``@``
  cut, then blanks (pyais's ``get_str``).

Only a payload that is at least as long as its type's full layout is sliced
here (:data:`FULL_BITS`); shorter ones (whose fields pyais truncates or
leaves out), every other type, type 24 parts other than A and B, and type 24
part B of auxiliary craft (another layout) are marked for the pyais path by
:func:`slice_batch`. The caller decodes those one by one with pyais.

Fill bits only shorten the payload: a field that ends before
``6 * len(payload) - fill`` has the same bits with or without them, which is
why the full-length test is all the exactness needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FULL_BITS", "FastFields", "armour_table", "slice_batch", "slice_flat", "slice_flat_numpy"]

FULL_BITS = {1: 168, 2: 168, 3: 168, 18: 168, 19: 312, 27: 96, 5: 424}
"""Bits of the full layout of each type sliced here (type 24: 160 for part A, 168 for part B)."""
TYPE24_A_BITS = 160
TYPE24_B_BITS = 168
_MAX_CHARS = 71  # 424 bits of type 5, rounded up to characters


def armour_table() -> np.ndarray:
    """Six-bit value of every byte, as pyais's bit vector de-armours it (bytes outside ``0``-``w`` give 0)."""
    table = np.zeros(256, dtype=np.int64)
    for c in range(48, 120):
        table[c] = c - 48 - 8 if c - 48 > 40 else c - 48
    return table


try:  # the compiled slicer is optional: without numba the numpy one does the work
    from ingest import fastdecode_numba as compiled
except ImportError:  # pragma: no cover - numba is a dependency; a broken install falls back
    compiled = None  # type: ignore[assignment]

_ARMOUR = armour_table()
_ARMOUR_U8 = _ARMOUR.astype(np.uint8)
_SIXBIT_CHAR = np.array([v + 64 if v < 32 else v for v in range(64)], dtype=np.uint8)


@dataclass
class FastFields:
    """Fields of a batch sliced with numpy, one entry per payload of the batch.

    ``fast`` marks the payloads decoded here; the other entries are
    meaningless (the caller decodes those payloads with pyais). Missing
    values are NaN; ``status`` is -1 for types without one.
    """

    msg_type: np.ndarray  # int64, type of every payload (first six bits; -1 for an empty one)
    fast: np.ndarray  # bool
    mmsi: np.ndarray  # int64
    status: np.ndarray  # int64
    lat: np.ndarray  # float64
    lon: np.ndarray
    sog: np.ndarray
    cog: np.ndarray
    heading: np.ndarray
    partno: np.ndarray  # int64 (type 24)
    ship_code: np.ndarray  # int64 (5, 19, 24 B): the ship type as sent
    to_bow: np.ndarray  # float64 (5, 19, 24 B)
    to_stern: np.ndarray
    to_port: np.ndarray
    to_starboard: np.ndarray
    name: np.ndarray  # uint8 (n, 20): six-bit characters of the name as ASCII (5, 19, 24 A)


def _field(chars: np.ndarray, offset: int, width: int, signed: bool = False) -> np.ndarray:
    """Bits ``[offset, offset + width)`` of every row of a six-bit character matrix, as int64."""
    first = offset // 6
    last = (offset + width - 1) // 6
    value = np.zeros(chars.shape[0], dtype=np.int64)
    for c in range(first, last + 1):
        value = (value << 6) | chars[:, c]
    value = (value >> (6 * (last + 1) - (offset + width))) & ((1 << width) - 1)
    if signed:
        value = value - ((value >> (width - 1)) << width)
    return value


def _text(chars: np.ndarray, offset: int, n_chars: int) -> np.ndarray:
    """Six-bit text of ``n_chars`` characters at ``offset``: an (n, n_chars) uint8 ASCII matrix."""
    out = np.empty((chars.shape[0], n_chars), dtype=np.uint8)
    for k in range(n_chars):
        out[:, k] = _SIXBIT_CHAR[_field(chars, offset + 6 * k, 6)]
    return out


def slice_batch(payloads: list[str], fills: list[int]) -> FastFields:
    """Slice a batch of ASCII payloads (non-empty) and their fill bits into fields.

    Parameters
    ----------
    payloads : list of str
        Armoured payloads (ASCII, at least one character each).
    fills : list of int
        Fill bits of each payload (0-5).

    Returns
    -------
    FastFields
        One entry per payload; ``fast`` is False for the payloads left to pyais.
    """
    n = len(payloads)
    lengths = np.fromiter((len(p) for p in payloads), dtype=np.int64, count=n)
    flat = np.frombuffer("".join(payloads).encode("ascii"), dtype=np.uint8)
    return slice_flat(flat, lengths, np.asarray(fills, dtype=np.int64))


def slice_flat(
    flat: np.ndarray, lengths: np.ndarray, fills: np.ndarray, starts: np.ndarray | None = None,
    *, kernel: str = "auto",
) -> FastFields:  # fmt: skip
    """:func:`slice_batch` of payloads given as offsets into one buffer.

    With numba installed (``kernel="auto"``) the compiled slicer of
    :mod:`ingest.fastdecode_numba` does it in one pass; ``kernel="numpy"`` (and
    a missing numba) takes :func:`slice_flat_numpy`, the reference. Both give
    the same fields, bit for bit.
    """
    if kernel not in ("auto", "numpy"):
        raise ValueError(f"kernel must be 'auto' or 'numpy', got {kernel!r}")
    if compiled is None or kernel == "numpy":
        return slice_flat_numpy(flat, lengths, fills, starts)
    n = lengths.size
    lengths = np.ascontiguousarray(lengths, dtype=np.int64)
    if starts is None:
        starts = _end_to_end(lengths)
    fields = _defaults(n)
    if n:
        compiled.slice_into(
            np.ascontiguousarray(flat, dtype=np.uint8), np.ascontiguousarray(starts, dtype=np.int64), lengths,
            np.ascontiguousarray(fills, dtype=np.int64), _ARMOUR_U8, _SIXBIT_CHAR, fields.msg_type, fields.fast,
            fields.mmsi, fields.status, fields.lat, fields.lon, fields.sog, fields.cog, fields.heading,
            fields.partno, fields.ship_code, fields.to_bow, fields.to_stern, fields.to_port,
            fields.to_starboard, fields.name,
        )  # fmt: skip
    return fields


def _end_to_end(lengths: np.ndarray) -> np.ndarray:
    """Offsets of payloads of ``lengths`` that follow each other in one buffer."""
    starts = np.zeros(lengths.size, dtype=np.int64)
    if lengths.size > 1:
        np.cumsum(lengths[:-1], out=starts[1:])
    return starts


def _defaults(n: int) -> FastFields:
    """Fields of ``n`` payloads before slicing: NaN, ``status`` -1, no ship type, blank names, none sliced.

    ``msg_type``, ``mmsi`` and ``partno`` are left for the slicer (every payload has them).
    """
    nan = np.full(n, np.nan)
    return FastFields(
        msg_type=np.empty(n, dtype=np.int64), fast=np.zeros(n, dtype=bool), mmsi=np.empty(n, dtype=np.int64),
        status=np.full(n, -1, dtype=np.int64), lat=nan, lon=nan.copy(), sog=nan.copy(), cog=nan.copy(),
        heading=nan.copy(), partno=np.empty(n, dtype=np.int64), ship_code=np.zeros(n, dtype=np.int64),
        to_bow=nan.copy(), to_stern=nan.copy(), to_port=nan.copy(), to_starboard=nan.copy(),
        name=np.zeros((n, 20), dtype=np.uint8),
    )  # fmt: skip


def slice_flat_numpy(
    flat: np.ndarray, lengths: np.ndarray, fills: np.ndarray, starts: np.ndarray | None = None
) -> FastFields:
    """:func:`slice_flat` with numpy array operations: the reference.

    Parameters
    ----------
    flat : numpy.ndarray
        uint8, ASCII bytes holding every payload (end to end when ``starts`` is None).
    lengths : numpy.ndarray
        int64, characters of each payload (at least one).
    fills : numpy.ndarray
        int64, fill bits of each payload (0-5).
    starts : numpy.ndarray, optional
        int64, offset of each payload in ``flat``; by default the payloads follow each other.

    Returns
    -------
    FastFields
        One entry per payload; ``fast`` is False for the payloads left to pyais.
    """
    n = lengths.size
    if starts is None:
        starts = _end_to_end(lengths)
    bits = 6 * lengths - fills
    last = max(flat.size - 1, 0)
    # six-bit values in bytes (the character matrices stay small), de-armoured after the gather
    msg_type = _ARMOUR_U8[flat[starts]].astype(np.int64) if n else np.zeros(0, dtype=np.int64)
    msg_type = np.where(bits >= 6, msg_type, -1)

    def char_matrix(rows: np.ndarray, width: int) -> np.ndarray:
        """The first ``width`` six-bit values of the payloads ``rows`` (0 past a payload's end)."""
        column = np.arange(width)[None, :]
        index = np.minimum(starts[rows, None] + column, last)
        return np.where(column < lengths[rows, None], _ARMOUR_U8[flat[index]], 0)

    # 28 characters (168 bits) hold every field of 1, 2, 3, 18, 24 and 27 and the MMSI and part
    # number of all; types 5 and 19 are sliced from their own wider rows
    everyone = np.arange(n)
    chars = char_matrix(everyone, 28) if n else np.zeros((0, 28), np.uint8)

    mmsi = _field(chars, 8, 30)
    fields = _defaults(n)
    fields.msg_type, fields.mmsi, fields.partno = msg_type, mmsi, _field(chars, 38, 2)

    class_a = np.isin(msg_type, (1, 2, 3)) & (bits >= 168)
    class_b = ((msg_type == 18) & (bits >= 168)) | ((msg_type == 19) & (bits >= 312))
    long_range = (msg_type == 27) & (bits >= 96)
    type5 = (msg_type == 5) & (bits >= 424)
    part_a = (msg_type == 24) & (fields.partno == 0) & (bits >= TYPE24_A_BITS)
    auxiliary = (mmsi >= 980_000_000) & (mmsi <= 989_999_999)
    part_b = (msg_type == 24) & (fields.partno == 1) & (bits >= TYPE24_B_BITS) & ~auxiliary
    fields.fast = class_a | class_b | long_range | type5 | part_a | part_b

    if class_a.any():
        c = chars[class_a]
        fields.status[class_a] = _field(c, 38, 4)
        fields.sog[class_a] = _field(c, 50, 10) / 10.0
        fields.lon[class_a] = ((10 * _field(c, 61, 28, True) + 3) // 6) / 1e6
        fields.lat[class_a] = ((10 * _field(c, 89, 27, True) + 3) // 6) / 1e6
        fields.cog[class_a] = _field(c, 116, 12) / 10.0
        fields.heading[class_a] = _field(c, 128, 9).astype(np.float64)
    if class_b.any():
        c = chars[class_b]
        fields.sog[class_b] = _field(c, 46, 10) / 10.0
        fields.lon[class_b] = ((10 * _field(c, 57, 28, True) + 3) // 6) / 1e6
        fields.lat[class_b] = ((10 * _field(c, 85, 27, True) + 3) // 6) / 1e6
        fields.cog[class_b] = _field(c, 112, 12) / 10.0
        fields.heading[class_b] = _field(c, 124, 9).astype(np.float64)
    if long_range.any():
        c = chars[long_range]
        fields.status[long_range] = _field(c, 40, 4)
        fields.lon[long_range] = ((10000 * _field(c, 44, 18, True) + 3) // 6) / 1e6
        fields.lat[long_range] = ((10000 * _field(c, 62, 17, True) + 3) // 6) / 1e6
        fields.sog[long_range] = _field(c, 79, 6).astype(np.float64)
        fields.cog[long_range] = _field(c, 85, 9).astype(np.float64)
    for mask, name_at, ship_at, dims_at, width in (
        ((msg_type == 19) & class_b, 143, 263, 271, 52),
        (type5, 112, 232, 240, _MAX_CHARS),
        (part_b, None, 40, 132, 28),
        (part_a, 40, None, None, 28),
    ):
        if not mask.any():
            continue
        c = chars[mask] if width == 28 else char_matrix(np.flatnonzero(mask), width)
        if name_at is not None:
            fields.name[mask] = _text(c, name_at, 20)
        if ship_at is not None:
            fields.ship_code[mask] = _field(c, ship_at, 8)
        if dims_at is not None:
            fields.to_bow[mask] = _field(c, dims_at, 9)
            fields.to_stern[mask] = _field(c, dims_at + 9, 9)
            fields.to_port[mask] = _field(c, dims_at + 18, 6)
            fields.to_starboard[mask] = _field(c, dims_at + 24, 6)
    return fields


def names(matrix: np.ndarray) -> list[str | None]:
    """The names of an (n, 20) ASCII matrix as pyais gives them: ``@`` cut from the end, then blanks; empty -> None."""
    raw = matrix.tobytes()
    w = matrix.shape[1] if matrix.ndim == 2 else 20
    out: list[str | None] = []
    for i in range(0, len(raw), w):
        text = raw[i : i + w].decode("ascii").rstrip("@").strip()
        out.append(text or None)
    return out
