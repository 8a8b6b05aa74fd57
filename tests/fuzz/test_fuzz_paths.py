"""The fast decoder gives what the pyais decoder gives, on fuzzed streams (the long run: ``make fuzz``)."""

from __future__ import annotations

import random

from tests.fuzz.draw import RandomDraw
from tests.fuzz.nmea_cases import NmeaCase, nmea_case
from tests.fuzz.paths import compare_paths

LINES = 20_000


def _cases(seed: int, lines: int) -> list[NmeaCase]:
    rng = random.Random(seed)
    out: list[NmeaCase] = []
    total = 0
    while total < lines:
        case = nmea_case(RandomDraw(rng))
        out.append(case)
        total += len(case.lines)
    return out


def test_fast_and_pyais_decoders_agree_on_20000_fuzzed_lines() -> None:
    cases = _cases(18, LINES)
    reasons = set()
    for i, case in enumerate(cases):
        reasons |= set(compare_paths(case, frames=i % 50 == 0))
    assert sum(len(c.lines) for c in cases) >= LINES
    assert {"bad_checksum", "decode_error", "malformed_sentence"} <= reasons  # the damage reached the decoders


def test_fast_and_pyais_decoders_agree_on_one_long_stream() -> None:
    """All the cases of a seed as one stream: batches of thousands of messages, flushed mid-stream."""
    cases = _cases(19, LINES // 2)
    lines = [line for c in cases for line in c.lines]
    receive = [rt for c in cases for rt in c.receive_ms]
    for records in (False, True):
        compare_paths(NmeaCase(lines, receive, {"records": records, "dedup_window_s": 1.0}))
