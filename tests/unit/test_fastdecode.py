"""The compiled bit slicer gives the numpy reference's fields bit for bit, and pyais's values."""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pyais
import pytest

from ingest import fastdecode
from ingest.fastdecode import slice_batch, slice_flat, slice_flat_numpy

TYPES = [1, 2, 3, 5, 18, 19, 24, 27, 4, 8, 21]


def armoured(value: int) -> str:
    return chr(value + 48) if value < 40 else chr(value + 56)


def random_payloads(rng: random.Random, n: int) -> tuple[list[str], list[int]]:
    payloads, fills = [], []
    for _ in range(n):
        kind = rng.choice(TYPES)
        size = rng.choice([rng.randrange(1, 80), 28, 27, 16, 17, 52, 51, 71, 70, 72])
        chars = [armoured(kind)] + [armoured(rng.randrange(64)) for _ in range(size - 1)]
        if kind == 24 and size > 6:  # part numbers 0-3 at bits 38-39
            chars[6] = armoured((rng.randrange(64) & 0b110011) | (rng.randrange(4) << 2))
        if rng.random() < 0.02:  # a byte outside the armour's alphabet
            chars[rng.randrange(size)] = rng.choice("x~!`{ ")
        payloads.append("".join(chars))
        fills.append(rng.randrange(6))
    return payloads, fills


@pytest.mark.skipif(fastdecode.compiled is None, reason="numba is not installed: the numpy slicer is the only one")
def test_the_compiled_slicer_gives_the_reference_fields_bit_for_bit() -> None:
    rng = random.Random(11)
    payloads, fills = random_payloads(rng, 20_000)
    lengths = np.array([len(p) for p in payloads], dtype=np.int64)
    flat = np.frombuffer("".join(payloads).encode("ascii"), dtype=np.uint8)
    compiled = slice_flat(flat, lengths, np.array(fills))
    reference = slice_flat_numpy(flat, lengths, np.array(fills))
    assert compiled.fast.sum() > 5_000 and (~compiled.fast).sum() > 5_000
    for field in dataclasses.fields(reference):
        got, want = getattr(compiled, field.name), getattr(reference, field.name)
        assert got.dtype == want.dtype and got.shape == want.shape, field.name
        if want.dtype.kind == "f":  # NaN where a type has no such field: the same bits, NaN included
            assert np.array_equal(got.view(np.int64), want.view(np.int64)), field.name
        else:
            np.testing.assert_array_equal(got, want, err_msg=field.name)
    # payloads where they lie in a larger buffer (the decoder's batches): the same fields
    starts = np.cumsum(lengths + 3) - lengths - 3
    spaced = np.full(int(starts[-1] + lengths[-1] + 3), ord(","), dtype=np.uint8)
    for start, payload in zip(starts.tolist(), payloads, strict=True):
        spaced[start : start + len(payload)] = np.frombuffer(payload.encode("ascii"), dtype=np.uint8)
    offset = slice_flat(spaced, lengths, np.array(fills), starts)
    np.testing.assert_array_equal(offset.lat, compiled.lat)
    np.testing.assert_array_equal(offset.name, compiled.name)


def test_sliced_positions_are_the_values_pyais_decodes() -> None:
    rng = random.Random(5)
    payloads, fills = random_payloads(rng, 3_000)
    f = slice_batch(payloads, fills)
    checked = 0
    alphabet = {armoured(v) for v in range(64)}
    for i in np.flatnonzero(f.fast & np.isin(f.msg_type, (1, 2, 3, 18, 27))).tolist():
        if not set(payloads[i]) <= alphabet:
            continue
        fill = fills[i]
        msg = pyais.decode(f"!AIVDM,1,1,,A,{payloads[i]},{fill}*00", error_if_checksum_invalid=False)
        assert msg.mmsi == f.mmsi[i]
        for ours, theirs in ((f.lat[i], msg.lat), (f.lon[i], msg.lon), (f.sog[i], msg.speed), (f.cog[i], msg.course)):
            assert ours == float(theirs), (payloads[i], ours, theirs)
        checked += 1
    assert checked > 500
