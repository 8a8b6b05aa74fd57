"""ingest.nmea: framing, times, multipart, duplicates, records, on hand-made sentences.

Sentences are built here with pyais's encoder for the payload and a checksum
computed in the test (XOR of the characters between the delimiter and ``*``).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from datetime import UTC, datetime

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyais.encode import encode_dict

from ingest.nmea import NmeaDecoder, decode_paths, epoch_to_ms, line_time_ms
from ingest.records import Reason, RejectCounter
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS

T0_S = 1_700_000_000  # 2023-11-14T22:13:20Z
T0_MS = T0_S * 1000


def xor(text: str) -> int:
    value = 0
    for ch in text.encode("ascii"):
        value ^= ch
    return value


def payload(fields: dict) -> tuple[str, int]:
    """Armored payload and fill bits of one message (joined over fragments)."""
    parts = encode_dict(fields, talker_id="AI")
    chunks = [p.split(",") for p in parts]
    return "".join(c[5] for c in chunks), int(chunks[-1][6].split("*")[0])


def sentence(data: str, fill: int = 0, *, talker: str = "AI", n: int = 1, i: int = 1, seq: str = "", chan: str = "A",
             kind: str = "VDM") -> str:  # fmt: skip
    body = f"{talker}{kind},{n},{i},{seq},{chan},{data},{fill}"
    return f"!{body}*{xor(body):02X}"


def tag(body: str) -> str:
    return f"\\{body}*{xor(body):02X}\\"


def pghp(when: datetime) -> str:
    ms = when.microsecond // 1000
    body = f"PGHP,1,{when.year},{when.month},{when.day},{when.hour},{when.minute},{when.second},{ms},219,,,1,00"
    return f"${body}*{xor(body):02X}"


POS = {
    "type": 1,
    "mmsi": 211234567,
    "lat": 54.1,
    "lon": 10.2,
    "speed": 12.3,
    "course": 45.6,
    "heading": 44,
    "status": 0,
}


def pos_payload(mmsi: int = 211234567, **over) -> tuple[str, int]:
    return payload(POS | {"mmsi": mmsi} | over)


def one(line: str, receive_time_ms: int | None = None, **kw) -> NmeaDecoder:
    d = NmeaDecoder(**kw)
    d.feed(line, receive_time_ms)
    d.finish()
    return d


# ---------------------------------------------------------------- framing


def test_valid_sentence_gives_one_position_with_all_columns():
    data, fill = pos_payload()
    d = one(sentence(data, fill), receive_time_ms=T0_MS)
    frame = d.take_positions()
    assert list(frame.columns) == list(POSITION_COLUMNS)
    assert {c: str(t) for c, t in frame.dtypes.items()} == POSITION_COLUMNS
    row = frame.iloc[0]
    assert (row.time_ms, row.mmsi, row.msg_type, row.ship_class, row.nav_status) == (
        T0_MS,
        211234567,
        1,
        "A",
        0,
    )
    assert row.lat == pytest.approx(54.1, abs=1e-5) and row.lon == pytest.approx(10.2, abs=1e-5)
    assert (row.sog_knots, row.cog_deg, row.heading_deg) == pytest.approx((12.3, 45.6, 44.0))
    assert d.stats.messages == 1 and d.stats.rejected == {}


def test_bad_checksum_is_rejected_and_counted():
    data, fill = pos_payload()
    good = sentence(data, fill)
    bad = good[:-2] + f"{(int(good[-2:], 16) ^ 1):02X}"
    rejects = RejectCounter()
    d = one(bad, T0_MS, rejects=rejects)
    assert d.take_positions().empty
    assert d.stats.rejected == {"bad_checksum": 1} and rejects.as_dict() == {"bad_checksum": 1}


@pytest.mark.parametrize("talker", ["AI", "AB", "BS", "SA", "BY", "SS", "--"])
@pytest.mark.parametrize("kind", ["VDM", "VDO"])
def test_any_talker_and_own_ship_sentences_decode(talker, kind):
    data, fill = pos_payload()
    d = one(sentence(data, fill, talker=talker, kind=kind), T0_MS)
    assert len(d.take_positions()) == 1


@pytest.mark.parametrize(
    "line",
    [
        "$GPRMC,213950.00,A,5250.8262,N,00541.3190,E,0.0,,070420,,,A*79",
        "$PFOO,INVALID",
        "garbage text",
        "# a comment",
        "12345",  # a number alone is not an epoch before a sentence
    ],
)
def test_lines_that_are_not_ais_are_counted_as_not_ais(line):
    d = one(line)
    assert d.stats.rejected == {"not_ais": 1}


def test_blank_lines_are_skipped_uncounted():
    d = NmeaDecoder()
    for line in ["", "\n", "   \r\n"]:
        d.feed(line)
    assert d.stats.lines == 0 and d.stats.rejected == {}


@pytest.mark.parametrize(
    "trailer", [",s1234,d-100,T12.3,x1,1357134218", ",1357134218", "\\x0d\\x0a", "\r\n"]
)
def test_text_after_the_checksum_is_ignored(trailer):
    data, fill = pos_payload()
    d = one(sentence(data, fill) + trailer, T0_MS)
    assert len(d.take_positions()) == 1 and d.stats.rejected == {}


def test_trailing_unix_time_is_a_time_only_when_asked():
    data, fill = pos_payload()
    line = sentence(data, fill) + ",s1234,d-100,1357134218"
    assert one(line, records=True).take_records()[0]["time"] is None
    rec = one(line, records=True, trailing_epoch=True).take_records()[0]
    assert rec["time"] == "2013-01-02T13:43:38.000Z"


@pytest.mark.parametrize(
    "line, reason",
    [
        ("!AIVDM,1,1,,A,139Lg1hP1s0fdB0Nu<p1j1H1P000,0", Reason.MALFORMED_SENTENCE),  # no '*'
        ("!AIVDM,1,1,,A,139Lg1hP1s0fdB0Nu<p1j1H1P000,0*G1", Reason.MALFORMED_SENTENCE),  # not hex
        (sentence("", 0), Reason.MALFORMED_SENTENCE),  # empty payload
        (sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000", 7), Reason.MALFORMED_SENTENCE),  # fill > 5
        (
            sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000", 0, n=0, i=1),
            Reason.MALFORMED_SENTENCE,
        ),  # 0 fragments
        (sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000", 0, n=1, i=2), Reason.MALFORMED_SENTENCE),
        (tag("c:1700000000") + "", Reason.MALFORMED_SENTENCE),  # tag block with no sentence
        (
            "\\c:1700000000*5\\" + sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000"),
            Reason.BAD_TAG_BLOCK,
        ),  # 1 hex digit
        (
            "\\c:1700000000*00\\" + sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000"),
            Reason.BAD_TAG_BLOCK,
        ),  # wrong sum
        (
            tag(":,c:1700000000") + sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000"),
            Reason.BAD_TAG_BLOCK,
        ),  # empty key
        (
            tag("c:soon") + sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000"),
            Reason.BAD_TAG_BLOCK,
        ),  # c: not a number
        (
            "\\c:1700000000*2A" + sentence("139Lg1hP1s0fdB0Nu<p1j1H1P000"),
            Reason.BAD_TAG_BLOCK,
        ),  # unclosed
        (sentence("H39Lg1h8DD000000000000000000", 0).replace("H39", "~39"), Reason.BAD_CHECKSUM),
        (
            sentence("w39Lg1hP1s0fdB0Nu<p1j1H1P000"),
            Reason.DECODE_ERROR,
        ),  # type 63: pyais has no decoder
        ("!AIVDM,1,1,,A,ä39Lg1hP1s0fdB0Nu<p1j1H1P000,0*00", Reason.MALFORMED_SENTENCE),  # not ASCII
    ],
)
def test_malformed_lines_are_rejected_with_their_reason(line, reason):
    d = one(line, T0_MS)
    assert d.stats.rejected == {str(reason): 1}


FRAMING = ("not_ais", "bad_checksum", "bad_tag_block", "malformed_sentence", "orphan_fragment")


def assert_every_line_accounted(d: NmeaDecoder, fed: int) -> None:
    """Each non-blank line is a framing reject, a $PGHP time, or a fragment of a complete message."""
    s = d.stats
    assert s.lines == fed
    framing = sum(n for reason, n in s.rejected.items() if reason in FRAMING)
    assert s.lines == framing + s.time_lines + s.fragments, s


TEXT = st.text(
    alphabet=st.sampled_from("!$\\*,:0123456789ABCDEFcsgAIVDMO-.\r\n ?`w@") | st.characters(),
    max_size=90,
)


@settings(max_examples=300, deadline=None)
@given(st.lists(TEXT, max_size=20))
def test_decoder_never_raises_on_arbitrary_text(lines):
    d = NmeaDecoder(records=True)
    for line in lines:
        d.feed(line, T0_MS)
    d.finish()
    d.take_positions(), d.take_statics(), d.take_records(), d.take_minute_stats()
    assert_every_line_accounted(d, sum(1 for line in lines if line.strip()))


def _fuzz_seed_lines() -> list[str]:
    five = [sentence(*pos_payload())]
    data, fill = payload(STATIC5)
    five += [
        sentence(data[:60], 0, n=2, i=1, seq="1"),
        sentence(data[60:], fill, n=2, i=2, seq="1"),
    ]
    return five


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2),
            st.integers(0, 80),
            st.text(max_size=4),
            st.booleans(),
            st.integers(0, 6),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_decoder_never_raises_on_mutated_sentences(edits):
    """Valid sentences with characters replaced, checksums recomputed or not, so garbage reaches pyais."""
    seeds = _fuzz_seed_lines()
    d = NmeaDecoder(records=True)
    for which, pos, text, fix_sum, fill in edits:
        line = seeds[which]
        body = line[1 : line.index("*")]
        fields = body.split(",")
        fields[6] = str(fill)
        body = ",".join(fields)
        body = body[:pos] + text + body[pos + len(text) :]
        checksum = xor(body) if fix_sum and body.isascii() else 0
        d.feed(f"!{body}*{checksum:02X}", T0_MS)
    d.finish()
    d.take_records()
    assert_every_line_accounted(d, len(edits))
    s = d.stats
    message_rejects = sum(n for reason, n in s.rejected.items() if reason not in FRAMING)
    assert (
        s.messages
        <= s.duplicates + sum(s.ignored.values()) + message_rejects + s.positions + s.statics
    )


def test_arbitrary_payloads_in_a_valid_frame_never_raise():
    d = NmeaDecoder()
    payloads = ["0", "1", "13", "5" * 80, "H" * 5, "K", "~~~~", "@@@@@@", "0" * 200]
    for data in payloads:
        for fill in range(6):
            d.feed(sentence(data, fill), T0_MS)
    d.finish()
    assert_every_line_accounted(d, len(payloads) * 6)
    assert d.stats.messages == len(payloads) * 6 - d.stats.rejected.get("malformed_sentence", 0)


# ---------------------------------------------------------------- times


def test_tag_block_time_in_seconds_and_milliseconds_and_source():
    data, fill = pos_payload()
    line_s = tag("s:rORBCOMM008,c:1700000000") + sentence(data, fill)
    line_ms = tag("c:1700000000123,s:x") + sentence(data, fill)
    assert line_time_ms(line_s) == T0_MS
    assert line_time_ms(line_ms) == T0_MS + 123
    d = NmeaDecoder(dedup_window_s=0)
    d.feed(line_s, receive_time_ms=5)
    d.feed(line_ms, receive_time_ms=5)
    assert d.take_positions().time_ms.tolist() == [T0_MS, T0_MS + 123]


def test_times_past_the_year_9999_are_not_times():
    data, fill = pos_payload()
    s = sentence(data, fill)
    d = NmeaDecoder(records=True, trailing_epoch=True)
    d.feed(tag("c:999999999999999") + s)  # 1e15 ms: year 33658
    d.feed(f"99999999999.5 {s}")  # seconds, year 5138: fine
    d.feed(f"9999999999999999 {s}")  # not an epoch
    d.feed(s + ",999999999999")  # 12 digits: milliseconds by magnitude
    records = d.take_records()
    assert d.stats.rejected == {"bad_tag_block": 1, "not_ais": 1}
    assert [r["time"] for r in records] == ["5138-11-16T09:46:39.500Z", "2001-09-09T01:46:39.999Z"]


def test_epoch_magnitude_rule():
    assert epoch_to_ms(1452468552.938) == 1452468552938
    assert epoch_to_ms(1452468552938) == 1452468552938
    assert epoch_to_ms(99_999_999_999) == 99_999_999_999_000  # below the threshold: seconds


def test_leading_epoch_and_time_order():
    data, fill = pos_payload()
    s = sentence(data, fill)
    assert line_time_ms(f"1452468552.938 {s}") == 1452468552938
    assert line_time_ms(s) is None
    assert line_time_ms("garbage") is None
    # tag block c: wins over the leading epoch, which wins over the receive time
    both = f"1452468552.938 {tag('c:1700000000')}{s}"
    assert line_time_ms(both) == T0_MS
    d = NmeaDecoder(dedup_window_s=0)
    d.feed(both, receive_time_ms=1)
    d.feed(f"1452468552.938 {s}", receive_time_ms=1)
    d.feed(s, receive_time_ms=1234)
    assert d.take_positions().time_ms.tolist() == [T0_MS, 1452468552938, 1234]


def test_gatehouse_time_applies_to_the_next_message_only():
    when = datetime(2010, 6, 11, 11, 46, 12, 386000, tzinfo=UTC)
    want_ms = int(when.timestamp() * 1000)
    a, fa = pos_payload(211000001)
    b, fb = pos_payload(211000002)
    d = NmeaDecoder(records=True)
    d.feed(pghp(when))
    d.feed(sentence(a, fa))
    d.feed(sentence(b, fb))
    times = [r["time"] for r in d.take_records()]
    assert times == ["2010-06-11T11:46:12.386Z", None]
    assert d.stats.lines == 3
    d2 = NmeaDecoder()
    d2.feed(pghp(when))
    d2.feed(sentence(a, fa), receive_time_ms=1)  # PGHP beats the receive time
    assert d2.take_positions().time_ms.tolist() == [want_ms]


def test_gatehouse_line_with_bad_date_is_malformed():
    body = "PGHP,1,2010,13,11,11,46,12,386,219,,,1,00"
    d = one(f"${body}*{xor(body):02X}")
    assert d.stats.rejected == {"malformed_sentence": 1}


def test_untimed_records_are_no_time_rejects_unless_records_are_kept():
    data, fill = pos_payload()
    d = one(sentence(data, fill))
    assert d.take_positions().empty and d.stats.rejected == {"no_time": 1}
    kept = one(sentence(data, fill), records=True)
    assert kept.take_positions().empty and kept.stats.rejected == {} and kept.stats.untimed == 1
    assert kept.take_records()[0]["time"] is None


# ---------------------------------------------------------------- multipart


STATIC5 = {"type": 5, "mmsi": 211234567, "shipname": "TEST SHIP", "to_bow": 100, "to_stern": 20, "to_port": 5,
           "to_starboard": 7, "ship_type": 70}  # fmt: skip


def five_fragments(seq: str, chan: str, mmsi: int = 211234567) -> list[str]:
    data, fill = payload(STATIC5 | {"mmsi": mmsi})
    head, tail = data[:60], data[60:]
    return [
        sentence(head, 0, n=2, i=1, seq=seq, chan=chan),
        sentence(tail, fill, n=2, i=2, seq=seq, chan=chan),
    ]


def test_multipart_across_channels_interleaved():
    a1, a2 = five_fragments("1", "A", 211000001)
    b1, b2 = five_fragments("1", "B", 211000002)
    d = NmeaDecoder(records=True)
    for line in [b1, a1, a2, b2]:  # the gpsd multiplexing order
        d.feed(line, T0_MS)
    d.finish()
    recs = d.take_records()
    assert [r["mmsi"] for r in recs] == [211000001, 211000002]
    assert all(
        r["name"] == "TEST SHIP" and r["length_m"] == 120.0 and r["ship_type"] == 70 for r in recs
    )
    assert d.stats.rejected == {}


def test_multipart_takes_the_first_fragments_time():
    f1, f2 = five_fragments("3", "A")
    d = NmeaDecoder()
    d.feed(tag("g:1-2-7,c:1700000000") + f1)
    d.feed(tag("g:2-2-7") + f2, receive_time_ms=T0_MS + 5000)
    assert d.take_statics().time_ms.tolist() == [T0_MS]


def test_orphans_are_counted_per_fragment():
    f1, f2 = five_fragments("4", "A")
    g1, _ = five_fragments("4", "A", 211000009)
    d = NmeaDecoder()
    d.feed(f2, T0_MS)  # fragment 2 with nothing pending
    d.feed(f1, T0_MS)
    d.feed(g1, T0_MS)  # a new fragment 1 on the same key orphans the pending one
    d.finish()  # and the end of input orphans g1
    assert d.stats.rejected == {"orphan_fragment": 3}
    assert d.stats.messages == 0


def test_orphan_fragment_expires_after_fragment_expiry_s():
    f1, f2 = five_fragments("5", "B")
    other, fo = pos_payload(211000003)
    d = NmeaDecoder(fragment_expiry_s=10)
    d.feed(f1, T0_MS)
    d.feed(sentence(other, fo), T0_MS + 9_000)
    assert d.stats.rejected == {}
    d.feed(sentence(other, fo, chan="B"), T0_MS + 10_500)  # feed time has passed the expiry
    assert d.stats.rejected == {"orphan_fragment": 1}
    d.feed(f2, T0_MS + 10_600)  # its partner comes too late
    assert d.stats.rejected == {"orphan_fragment": 2}
    assert d.take_statics().empty


def test_fragments_within_expiry_assemble():
    f1, f2 = five_fragments("6", "A")
    d = NmeaDecoder(fragment_expiry_s=10)
    d.feed(f1, T0_MS)
    d.feed(f2, T0_MS + 9_999)
    assert len(d.take_statics()) == 1 and d.stats.rejected == {}


# ---------------------------------------------------------------- duplicates


def test_duplicates_within_the_window_count_once_at_first_reception():
    data, fill = pos_payload()
    d = NmeaDecoder(dedup_window_s=10)
    d.feed(sentence(data, fill, talker="AI", chan="A"), T0_MS)
    d.feed(sentence(data, fill, talker="AB", chan="B"), T0_MS + 30)  # same report, another station
    d.feed(sentence(data, fill), T0_MS + 10_000)  # still within 10 s of the first reception
    d.feed(sentence(data, fill), T0_MS + 10_001)  # a new report
    other, fo = pos_payload(211000004)
    d.feed(sentence(other, fo), T0_MS + 40)  # another ship is not a duplicate
    assert d.take_positions().time_ms.tolist() == [T0_MS, T0_MS + 10_001, T0_MS + 40]
    assert d.stats.duplicates == 2 and d.stats.messages == 5


def test_messages_without_time_are_never_deduplicated():
    data, fill = pos_payload()
    d = NmeaDecoder(records=True)
    d.feed(sentence(data, fill))
    d.feed(sentence(data, fill))
    assert len(d.take_records()) == 2 and d.stats.duplicates == 0


# ---------------------------------------------------------------- records


def test_not_available_values_become_null_and_bad_positions_are_rejected():
    d = NmeaDecoder(records=True, dedup_window_s=0)
    na, fna = pos_payload(speed=102.3, course=360, heading=511)
    d.feed(sentence(na, fna), T0_MS)
    nopos, fnp = pos_payload(lat=91, lon=181)
    d.feed(sentence(nopos, fnp), T0_MS)
    bad_mmsi, fbm = pos_payload(mmsi=1193046)
    d.feed(sentence(bad_mmsi, fbm), T0_MS)
    rec = d.take_records()
    assert len(rec) == 1
    assert (
        rec[0]["sog_knots"] is None and rec[0]["cog_deg"] is None and rec[0]["heading_deg"] is None
    )
    assert d.stats.rejected == {"no_position": 1, "bad_mmsi": 1}


@pytest.mark.parametrize(("over", "field", "reason"), [
    ({"heading": 360}, "heading_deg", "heading_out_of_range"),
    ({"heading": 400}, "heading_deg", "heading_out_of_range"),
])
def test_a_heading_out_of_range_keeps_the_report_with_a_null_heading_and_counts_a_warning(tmp_path, over, field,
                                                                                             reason):
    kept = tmp_path / "rejects.jsonl"
    with RejectCounter(kept) as rc:
        d = NmeaDecoder(dedup_window_s=0, rejects=rc)
        data, fill = pos_payload(**over)
        d.feed(sentence(data, fill), T0_MS)
        good, gfill = pos_payload(mmsi=211234568)
        d.feed(sentence(good, gfill), T0_MS + 1000)
        d.finish()
        pos = d.take_positions().set_index("mmsi")
        counts = d.take_minute_counts()
    assert sorted(pos.index) == [211234567, 211234568]  # the ship stays in its minute
    assert math.isnan(pos.loc[211234567, field]) and pos.loc[211234568, field] == 44.0
    assert pos.loc[211234567, "lat"] == pytest.approx(54.1, abs=1e-4)
    assert pos.loc[211234567, "cog_deg"] == pytest.approx(45.6)
    assert d.stats.rejected == {} and d.stats.warnings == {reason: 1}
    assert rc.as_dict() == {} and rc.warnings_dict() == {reason: 1}
    (minute,) = counts.values()
    assert (minute.positions, minute.rejected, dict(minute.warnings)) == (2, 0, {reason: 1})
    assert json.loads(minute.warnings_json()) == {reason: 1}
    (line,) = [json.loads(x) for x in kept.read_text().splitlines()]
    assert line["reason"] == reason and line["kept"] is True


def test_type27_is_class_a_with_its_own_sentinels():
    data, fill = payload({"type": 27, "mmsi": 211234567, "lat": 54.1, "lon": 10.2, "speed": 63, "course": 511,
                          "status": 1})  # fmt: skip
    frame = one(sentence(data, fill), T0_MS).take_positions()
    row = frame.iloc[0]
    assert row.ship_class == "A" and row.msg_type == 27 and row.nav_status == 1
    assert math.isnan(row.sog_knots) and math.isnan(row.cog_deg) and math.isnan(row.heading_deg)
    assert row.lat == pytest.approx(54.1, abs=1 / 600) and row.lon == pytest.approx(
        10.2, abs=1 / 600
    )
    moving, fm = payload(
        {"type": 27, "mmsi": 211234567, "lat": 54.1, "lon": 10.2, "speed": 12, "course": 90}
    )
    row = one(sentence(moving, fm), T0_MS).take_positions().iloc[0]
    assert (row.sog_knots, row.cog_deg) == (12.0, 90.0)


def test_type18_is_class_b_and_type19_gives_position_and_static():
    b18, f18 = payload({"type": 18, "mmsi": 211234567, "lat": 54.1, "lon": 10.2, "speed": 5.5, "course": 10,
                        "heading": 11})  # fmt: skip
    b19, f19 = payload({"type": 19, "mmsi": 211234568, "lat": 54.2, "lon": 10.3, "speed": 6.5, "course": 20,
                        "heading": 21, "shipname": "NINETEEN", "ship_type": 37, "to_bow": 8, "to_stern": 4,
                        "to_port": 2, "to_starboard": 2})  # fmt: skip
    d = NmeaDecoder()
    d.feed(sentence(b18, f18), T0_MS)
    d.feed(sentence(b19, f19), T0_MS)
    pos = d.take_positions()
    assert pos.ship_class.tolist() == ["B", "B"] and pos.nav_status.tolist() == [-1, -1]
    st_ = d.take_statics()
    assert list(st_.columns) == list(STATIC_COLUMNS)
    assert {c: str(t) for c, t in st_.dtypes.items()} == STATIC_COLUMNS
    assert st_.iloc[0][["mmsi", "msg_type", "name", "length_m", "ship_class"]].tolist() == [
        211234568, 19, "NINETEEN", 12.0, "B"]  # fmt: skip


def test_type24_parts_merge_by_mmsi():
    a, fa = payload({"type": 24, "mmsi": 211234567, "partno": 0, "shipname": "BEE"})
    b, fb = payload({"type": 24, "mmsi": 211234567, "partno": 1, "ship_type": 37, "to_bow": 4, "to_stern": 7,
                     "to_port": 1, "to_starboard": 3})  # fmt: skip
    other, fo = payload({"type": 24, "mmsi": 211000005, "partno": 1, "ship_type": 30, "to_bow": 0, "to_stern": 0,
                         "to_port": 0, "to_starboard": 0})  # fmt: skip
    d = NmeaDecoder(records=True)
    for line in [sentence(b, fb), sentence(a, fa), sentence(other, fo)]:
        d.feed(line, T0_MS)
    recs = d.take_records()
    assert [(r["mmsi"], r["name"], r["ship_type"], r["length_m"]) for r in recs] == [
        (211234567, None, 37, 11.0),  # part B alone: no name yet
        (211234567, "BEE", 37, 11.0),  # part A merged with the B before it
        (211000005, None, 30, None),  # dimensions 0: length unknown
    ]
    assert all(r["ship_class"] == "B" and r["kind"] == "static" for r in recs)


def test_other_types_are_counted_by_type():
    base, fb = payload({"type": 4, "mmsi": 2190064, "lat": 55.0, "lon": 12.0})
    d = one(sentence(base, fb), T0_MS)
    assert d.stats.ignored == {4: 1} and d.stats.rejected == {}
    assert d.take_positions().empty


def test_record_keys_are_the_decode_interface():
    data, fill = pos_payload()
    rec = one(sentence(data, fill), T0_MS, records=True).take_records()[0]
    assert list(rec) == ["kind", "mmsi", "msg_type", "time", "lat", "lon", "sog_knots", "cog_deg", "heading_deg",
                         "nav_status", "ship_class", "name", "ship_type", "to_bow_m", "to_stern_m", "to_port_m",
                         "to_starboard_m", "length_m"]  # fmt: skip
    assert rec["time"] == "2023-11-14T22:13:20.000Z"
    json.dumps(rec, allow_nan=False)


def test_take_records_needs_records_on():
    with pytest.raises(ValueError, match="records=True"):
        NmeaDecoder().take_records()


# ---------------------------------------------------------------- minute stats


def test_minute_stats_per_utc_minute():
    a, fa = pos_payload(211000001)
    b, fb = pos_payload(211000002)
    d = NmeaDecoder()
    d.feed(sentence(a, fa), T0_MS + 1_000)  # T0 is 20 s into its minute
    d.feed(sentence(a, fa), T0_MS + 1_500)  # duplicate
    d.feed("$GPRMC,garbage")  # no own time: the latest feed time's minute
    d.feed(sentence(b, fb), T0_MS + 50_000)  # next minute
    d.feed(sentence(b, fb)[:-2] + "00", T0_MS + 50_000)  # bad checksum, has its own receive time
    frame = d.take_minute_stats()
    minute0 = T0_MS // 60_000 * 60_000
    assert frame.minute_ms.tolist() == [minute0, minute0 + 60_000]
    assert frame.messages.tolist() == [2, 1]
    assert frame.positions.tolist() == [1, 1]
    assert frame.duplicates.tolist() == [1, 0]
    assert frame.rejected.tolist() == [1, 1]
    assert [json.loads(x) for x in frame.rejects_json] == [{"not_ais": 1}, {"bad_checksum": 1}]
    assert d.take_minute_stats().empty


# ---------------------------------------------------------------- files


def test_decode_paths_reads_compressed_files_and_directories(tmp_path):
    import bz2
    import gzip
    import zipfile

    lines = []
    for k in range(4):
        data, fill = pos_payload(211000010 + k)
        lines.append(f"{T0_S + k}.000 {sentence(data, fill)}\n")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "b.nmea").write_text(lines[1])
    (tmp_path / "d" / "a.nmea.gz").write_bytes(gzip.compress(lines[0].encode()))
    (tmp_path / "c.bz2").write_bytes(bz2.compress(lines[2].encode()))
    with zipfile.ZipFile(tmp_path / "e.zip", "w") as z:
        z.writestr("x.txt", lines[3])
    result = decode_paths([tmp_path / "d", tmp_path / "c.bz2", tmp_path / "e.zip"])
    assert result.positions.mmsi.tolist() == [211000010, 211000011, 211000012, 211000013]
    assert len(result.records) == 4 and result.stats.positions == 4
    assert Counter(result.minute_stats.positions.tolist()) == Counter({4: 1})


def test_module_examples_pass():
    import doctest

    import ingest.nmea

    result = doctest.testmod(ingest.nmea, verbose=False, report=True)
    assert result.attempted > 0 and result.failed == 0
