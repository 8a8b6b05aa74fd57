"""Bounded fuzzing of the NMEA decoder and the log reader (the long run: python -m tests.fuzz)."""

from __future__ import annotations

import json
import tempfile
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings

from ingest.nmea import NmeaDecoder
from ingest.records import Reason
from tests.fuzz import corpus
from tests.fuzz.conftest import FUZZ
from tests.fuzz.invariants import (
    DECODER_REASONS,
    EXPORT_REASONS,
    FRAMING,
    InvariantError,
    RejectsTap,
    StrictDecoder,
    check_decoder,
    run_nmea,
    run_nmea_file,
)
from tests.fuzz.nmea_cases import NmeaCase
from tests.fuzz.strategies import nmea_files, nmea_streams


@settings(FUZZ, max_examples=150)
@given(nmea_streams())
def test_damaged_streams_keep_the_decoders_accounting(case: NmeaCase) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tap = RejectsTap(Path(tmp))
        try:
            reasons = run_nmea(case, tap)
        finally:
            tap.close()
    assert set(reasons) <= {str(r) for r in Reason}


@settings(FUZZ, max_examples=40)
@given(nmea_files())
def test_damaged_log_files_are_read_or_refused_with_a_source_error(case) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tap = RejectsTap(Path(tmp) / "rejects")
        try:
            run_nmea_file(case, Path(tmp) / "input", tap)
        finally:
            tap.close()


def test_the_reasons_the_checks_allow_are_all_in_the_vocabulary() -> None:
    vocabulary = {str(r) for r in Reason}
    assert DECODER_REASONS <= vocabulary and EXPORT_REASONS <= vocabulary
    assert "late" not in DECODER_REASONS | EXPORT_REASONS  # the live pipeline's, never a decoder's or reader's


def _stream(lines: list[str]) -> NmeaCase:
    return NmeaCase(lines, [None] * len(lines), {"records": True})


def test_clean_simulated_traffic_has_no_rejects_and_every_message_counted() -> None:
    lines = [line for _t, line in corpus.simulated_lines()[:600]]
    d = StrictDecoder(records=True)
    for line in lines:
        d.feed(line)
    d.finish()
    # independent count: a sentence "!xxVDM,n,i,..." ends a message when i == n
    messages = sum(1 for line in lines if line.split("!", 1)[1].split(",")[1:3] in (["1", "1"], ["2", "2"]))
    assert d.stats.messages == messages
    assert check_decoder(d, lines, None) == Counter()


def test_the_checks_fail_on_a_count_that_does_not_add_up() -> None:
    lines = [line for _t, line in corpus.simulated_lines()[:20]]
    d = StrictDecoder(records=True)
    for line in lines:
        d.feed(line)
    d.finish()
    with pytest.raises(InvariantError, match="lines counted"):
        check_decoder(d, [*lines, "!AIVDM,1,1,,A,line never fed,0*00"], None)


def test_the_strict_decoder_lets_out_what_feed_turns_into_a_reject() -> None:
    # a non-text line: feed's last-resort catch counts it, the fuzzers' decoder must raise
    lenient = NmeaDecoder()
    lenient.feed(12345)  # type: ignore[arg-type]
    assert lenient.stats.rejected == {"malformed_sentence": 1}
    with pytest.raises(AttributeError):
        StrictDecoder().feed(12345)  # type: ignore[arg-type]


def test_every_framing_reject_keeps_its_line_in_the_rejects_file(tmp_path: Path) -> None:
    good = corpus.messages()[0].sentences[0]
    lines = [good[:-2] + "00", "$GPRMC,1,2*00", "\\c:1*00\\" + good, good.replace("*", ""), good]
    tap = RejectsTap(tmp_path)
    try:
        reasons = run_nmea(_stream(lines), tap)
    finally:
        tap.close()
    assert sum(reasons[r] for r in FRAMING) == 4
    kept = [json.loads(x) for x in tap.path.read_text(encoding="utf-8").splitlines()]
    assert [k["input"] for k in kept] == lines[:4]
    assert [k["reason"] for k in kept] == ["bad_checksum", "not_ais", "bad_tag_block", "malformed_sentence"]
