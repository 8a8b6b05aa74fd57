"""ingest.nmea against the real corpora (gpsd, libais, pyais, dma_aislib, simpleais).

The reference values come from other decoders (gpsd, libais, pyais's own
tests: see each corpus's PROVENANCE.md). They keep the ITU "not available"
sentinels (lat 91, lon 181, sog 102.3, cog 360, heading 511; type 27: sog 63,
cog 511) where we give null, so a null of ours must meet a sentinel there,
and a report we reject must carry, in the reference, the value that makes it
invalid.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter, defaultdict
from datetime import UTC, datetime
from pathlib import Path

import pyais
import pytest

from ingest.nmea import NmeaDecoder, decode_paths, record_to_json
from ingest.records import RejectCounter
from tests.conftest import ais_corpus

USED_TYPES = {1, 2, 3, 5, 18, 19, 24, 27}
FRAMING = ("not_ais", "bad_checksum", "bad_tag_block", "malformed_sentence", "orphan_fragment")


# ------------------------------------------------------------------ helpers written for the tests


def first_type(lines: list[str]) -> int:
    """Message type from the first payload character (six-bit armoring, ITU-R M.1371 / AIVDM)."""
    sentence = lines[0][lines[0].index("!") :] if "!" in lines[0] else lines[0]
    c = ord(sentence.split(",")[5][0]) - 48
    return c - 8 if c > 40 else c


def decode_lines(lines: list[str]) -> NmeaDecoder:
    d = NmeaDecoder(records=True, rejects=RejectCounter())
    for line in lines:
        d.feed(line)
    d.finish()
    return d


def load_expected(corpus: str) -> list[dict]:
    path = ais_corpus(corpus) / "expected.jsonl"
    out = []
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        msg_type = rec["expected"].get("msg_type", first_type(rec["nmea"]))
        if msg_type in USED_TYPES and first_type(rec["nmea"]) == msg_type:
            out.append(rec | {"type": msg_type})
    return out


def xor(text: str) -> int:
    value = 0
    for ch in text.encode("ascii"):
        value ^= ch
    return value


def sentinel(field: str, msg_type: int) -> float:
    if msg_type == 27:
        return {"sog": 63, "cog": 511}[field]
    return {"sog": 102.3, "cog": 360, "heading": 511}[field]


def close(ours: float, theirs: float, field: str, rec: dict) -> bool:
    decimals = rec.get("rounded_to_decimals", {}).get(field)
    if decimals is not None:
        return round(ours, decimals) == pytest.approx(theirs, abs=10 ** (-decimals) / 2 + 1e-9)
    if field in ("lat", "lon"):
        # float32 in libais; type 27 (1/10 minute) printed by gpsd to 4 decimals
        tol = 6e-5 if rec["type"] == 27 else 2e-5
    else:
        tol = 1e-4  # libais's float32 speeds and courses
    return abs(ours - theirs) <= tol


def clean_name(name: str | None) -> str:
    return (name or "").replace("@", " ").strip()


def justified_reject(reason: str, exp: dict, msg_type: int, nmea: list[str]) -> bool:
    """A reject is right when the reference shows the value that makes the report invalid."""
    lat, lon = exp.get("lat"), exp.get("lon")
    if (lat is None or lon is None) and reason in (
        "no_position",
        "lat_out_of_range",
        "lon_out_of_range",
    ):
        msg = pyais.decode(
            *[line[line.index("!") :] for line in nmea]
        )  # partial reference: take pyais's
        lat, lon = msg.lat, msg.lon
    if reason == "no_position":
        return lat is None or lon is None or lat == 91 or lon == 181
    if reason == "lat_out_of_range":
        return abs(lat) > 90 and lat != 91
    if reason == "lon_out_of_range":
        return abs(lon) > 180 and lon != 181
    if reason == "heading_out_of_range":
        return 360 <= exp["heading"] < 511
    if reason == "cog_out_of_range":
        return exp["cog"] > (360 if msg_type != 27 else 511) or (
            msg_type == 27 and 360 <= exp["cog"] < 511
        )
    if reason == "bad_checksum":
        return any(xor(line[line.index("!") + 1 : line.index("*")]) != int(line[line.index("*") + 1 :][:2], 16)
                   for line in nmea)  # fmt: skip
    if reason == "bad_mmsi":
        return not 100_000_000 <= exp["mmsi"] <= 999_999_999
    return False


def check_expected(rec: dict) -> None:
    exp, msg_type, nmea = rec["expected"], rec["type"], rec["nmea"]
    d = decode_lines(nmea)
    records = d.take_records()
    rejected = d.stats.rejected
    where = f"{rec.get('source_file', rec.get('source'))}: {nmea}"
    assert "decode_error" not in rejected and "malformed_sentence" not in rejected, where
    if "bad_checksum" in rejected:  # some reference tests decode sentences whose checksum is wrong
        assert not records and justified_reject("bad_checksum", exp, msg_type, nmea), where
        return
    positions = [r for r in records if r["kind"] == "position"]
    statics = [r for r in records if r["kind"] == "static"]
    if msg_type in (1, 2, 3, 18, 19, 27):
        if not positions:
            assert len(rejected) == 1, where
            (reason,) = rejected
            assert justified_reject(reason, exp, msg_type, nmea), f"{reason} for {exp} in {where}"
        else:
            (p,) = positions
            assert p["msg_type"] == msg_type and p["ship_class"] == (
                "A" if msg_type in (1, 2, 3, 27) else "B"
            )
            if "mmsi" in exp:
                assert p["mmsi"] == exp["mmsi"], where
            for field, ours in (("lat", p["lat"]), ("lon", p["lon"])):
                if field in exp:
                    assert close(ours, exp[field], field, rec), (
                        f"{field} {ours} != {exp[field]} in {where}"
                    )
            for field, ours in (
                ("sog", p["sog_knots"]),
                ("cog", p["cog_deg"]),
                ("heading", p["heading_deg"]),
            ):
                if field not in exp:
                    continue
                if ours is None:  # not available, or out of range: kept, nulled, counted as a field warning
                    out_of_range = field in ("cog", "heading") and exp[field] != sentinel(field, msg_type) \
                        and justified_reject(f"{field}_out_of_range", exp, msg_type, nmea)
                    assert exp[field] == sentinel(field, msg_type) or (
                        out_of_range and d.stats.warnings.get(f"{field}_out_of_range") == 1
                    ), f"{field} null vs {exp[field]} in {where}"
                else:
                    assert close(ours, exp[field], field, rec), (
                        f"{field} {ours} != {exp[field]} in {where}"
                    )
            if "nav_status" in exp:
                assert p["nav_status"] == exp["nav_status"], where
    if msg_type in (5, 19, 24):
        assert statics, f"no static record for {where} (rejected {rejected})"
        s = statics[-1]  # type 24: the last part carries what is known of both
        if "mmsi" in exp:
            assert s["mmsi"] == exp["mmsi"], where
        if "shipname" in exp:
            assert clean_name(s["name"]) == clean_name(exp["shipname"]), where
        if "ship_type" in exp:
            assert (s["ship_type"] or 0) == exp["ship_type"], where
        for side in ("to_bow", "to_stern", "to_port", "to_starboard"):
            if side in exp:
                assert s[f"{side}_m"] == exp[side], f"{side} in {where}"
        if "to_bow" in exp and "to_stern" in exp:
            total = exp["to_bow"] + exp["to_stern"]
            assert s["length_m"] == (total if total > 0 else None), where
    if "tagblock_timestamp" in exp:
        want = datetime.fromisoformat(exp["tagblock_timestamp"].replace("Z", "+00:00"))
        got = datetime.fromisoformat(records[-1]["time"].replace("Z", "+00:00"))
        assert got == want, where


# ------------------------------------------------------------------ expected decodes


@pytest.mark.parametrize("corpus", ["gpsd", "libais", "pyais"])
def test_every_expected_message_of_our_types_decodes_as_the_reference(corpus):
    records = load_expected(corpus)
    assert records, f"no messages of types {sorted(USED_TYPES)} in {corpus}/expected.jsonl"
    for rec in records:
        check_expected(rec)


def test_expected_corpora_cover_every_type_we_use():
    seen = Counter()
    for corpus in ("gpsd", "libais", "pyais"):
        seen.update(r["type"] for r in load_expected(corpus))
    assert set(seen) == USED_TYPES
    assert seen[1] > 100 and seen[18] > 50 and seen[27] > 10


# ------------------------------------------------------------------ malformed input


def assert_accounted(d: NmeaDecoder, lines: list[str]) -> None:
    s = d.stats
    assert s.lines == sum(1 for line in lines if line.strip())
    framing = sum(n for reason, n in s.rejected.items() if reason in FRAMING)
    assert s.lines == framing + s.time_lines + s.fragments


def test_gpsd_no_output_lines_are_rejected_or_type24_parts():
    path = ais_corpus("gpsd") / "no_output.jsonl"
    entries = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(entries) == 143
    for entry in entries:
        d = decode_lines(entry["nmea"])
        assert_accounted(d, entry["nmea"])
        records = d.take_records()
        if records:
            # gpsd only emits a merged 24A+24B; we emit each part (ARCHITECTURE.md)
            assert {(r["kind"], r["msg_type"]) for r in records} == {("static", 24)}, entry
        else:
            assert d.stats.rejected, entry


def test_gpsd_sample_quirks():
    folder = ais_corpus("gpsd")
    lines = (folder / "sample.aivdm").read_text().splitlines()
    # the literal 8 characters \x0d\x0a after the checksum do not spoil a sentence
    quirky = [line for line in lines if line.endswith("\\x0d\\x0a")]
    assert len(quirky) == 2
    d = decode_lines(quirky)
    assert d.stats.messages == 1 and d.stats.fragments == 2 and d.stats.rejected == {}
    # the orphan second fragment without its leading "!" is not AIS; the rest: 102 messages
    d = decode_lines(lines)
    assert_accounted(d, lines)
    sentences = [line for line in lines if line.startswith("!")]
    assert d.stats.fragments == len(sentences) == 118
    assert d.stats.messages == 102
    assert d.stats.rejected["not_ais"] == sum(
        1 for line in lines if line.strip() and not line.startswith("!")
    )


PYAIS_BAD = {
    "IamNotAnAisMessage1111": "not_ais",
    "foobar": "not_ais",
    "$GPR00,A,B,C*29": "not_ais",
    "\\g:1-2-73874,n:157036,s:r003669945,c:12415440354*A\\!AIVDM,1,1,,B,15N4cJ005Jrek0H@9nDW5608EP,013": "bad_tag_block",
    "\\g:1-2-73874*A\\!AIVDM,1,1,,A,15MrVH0000KH<:V:NtBLoqFP2H9:,0*2F": "bad_tag_block",
    "\\s:blah,c:1747818025*5A\\!AAVDM,0,1,,B,16UK7Fi0?w4tQF0l4Q@>401v1PS;,0*0F": "bad_tag_block",
    # the same sentences without their broken tag blocks
    "!AIVDM,1,1,,B,15N4cJ005Jrek0H@9nDW5608EP,013": "malformed_sentence",  # no '*'
    "!AAVDM,0,1,,B,16UK7Fi0?w4tQF0l4Q@>401v1PS;,0*0F": "malformed_sentence",  # 0 fragments
    "$PGHP,1,2009,5,9,0,0,0,10,338,2,,1,09*17": "bad_checksum",
}


@pytest.mark.parametrize(
    "name", ["examples/sample.ais", "tests/mixed.txt", "examples/gatehouse.nmea"]
)
def test_pyais_files_with_bad_lines(name):
    lines = (ais_corpus("pyais") / name).read_text().splitlines()
    d = decode_lines(lines)
    assert_accounted(d, lines)
    for line in lines:
        if line in PYAIS_BAD:
            one = decode_lines([line])
            assert one.stats.rejected == {PYAIS_BAD[line]: 1}, line
    assert any(line in PYAIS_BAD for line in lines)


def test_pyais_bad_line_table_is_exercised_by_the_corpus():
    folder = ais_corpus("pyais")
    text = "".join((folder / n).read_text() for n in ("examples/sample.ais", "tests/mixed.txt"))
    for line, reason in PYAIS_BAD.items():
        if "*A\\" in line or reason == "not_ais":
            assert line in text, line
        d = decode_lines([line])
        assert d.stats.rejected == {reason: 1}, line


def test_pyais_capture_with_empty_payloads():
    lines = (ais_corpus("pyais") / "tests/nmea_data_sample.txt").read_text().splitlines()
    d = decode_lines(lines)
    assert_accounted(d, lines)
    empty = sum(1 for line in lines if line.startswith("!") and line.split(",")[5] == "")
    assert empty > 50
    assert d.stats.rejected["malformed_sentence"] == empty


def independent_messages(lines: list[str]) -> list[tuple[list[str], int | None]]:
    """In-order reassembly per (talker, channel, sequence id), written for the tests: (sentences, epoch ms)."""
    pending: dict[tuple, list] = {}
    done = []
    for line in lines:
        t = None
        m = re.match(r"^(\d+\.\d+)\s+(.*)$", line)
        if m:
            t, line = round(float(m.group(1)) * 1000), m.group(2)
        if not line.startswith("!"):
            continue
        f = line.split(",")
        n, i, key = int(f[1]), int(f[2]), (f[0][1:3], f[4], f[3])
        if n == 1:
            done.append(([line], t))
        elif i == 1:
            pending[key] = [[line], t]
        elif key in pending and len(pending[key][0]) == i - 1:
            pending[key][0].append(line)
            if i == n:
                done.append(tuple(pending.pop(key)))
        else:
            pending.pop(key, None)
    return done


@pytest.mark.parametrize(
    "name, reasons",
    [
        (
            "small_cb_example.txt",
            {"bad_tag_block": 1, "malformed_sentence": 1, "not_ais": 1, "orphan_fragment": 1},
        ),
        ("retry_example.txt", {"orphan_fragment": 2}),
    ],
)
def test_dma_aislib_edge_cases(name, reasons):
    lines = (ais_corpus("dma_aislib") / name).read_text().splitlines()
    d = decode_lines(lines)
    assert_accounted(d, lines)
    assert d.stats.rejected == reasons
    # every sentence with a leading "!" that completes a message in order is decoded
    bare = [line[line.index("!") :] for line in lines if "!" in line and not line.startswith("\\:")]
    assert d.stats.messages == len(independent_messages(bare))


def test_dma_aislib_named_edge_lines():
    lines = (ais_corpus("dma_aislib") / "small_cb_example.txt").read_text().splitlines()
    want = {
        "\\:,c:1364272372*4E\\!AIVDM,1,1,,C,18153ogP?w1dD@@`JiRN4?wp0000,0*48": "bad_tag_block",
        "\\c:1354719388*56\\": "malformed_sentence",
        "$PFOO,INVALID": "not_ais",
        "!BSVDO,2,2,2,A,0000,0*0F": "orphan_fragment",
    }
    for line, reason in want.items():
        assert line in lines
        assert decode_lines([line]).stats.rejected == {reason: 1}
    # a corrupt trailing time after a valid checksum does not spoil the sentence
    corrupt = next(line for line in lines if "1daasd4218" in line)
    assert decode_lines([corrupt]).stats.positions == 1


# ------------------------------------------------------------------ times


def test_gatehouse_times_of_dma_stream():
    lines = (ais_corpus("dma_aislib") / "stream_example.txt").read_text().splitlines()
    result = decode_paths([ais_corpus("dma_aislib") / "stream_example.txt"])
    assert result.stats.untimed == 0 and result.stats.time_lines == 4051
    # independent: the time of each message is the last $PGHP line before its first fragment
    pghp_ms = None
    want = Counter()
    group: list[str] = []
    for line in lines + ["$END"]:
        if line.startswith("!") and not group:
            group_time = pghp_ms
        if line.startswith("!"):
            group.append(line)
            f = line.split(",")
            if f[1] == f[2]:
                try:
                    msg = pyais.decode(*group)
                    want[(msg.mmsi, group_time)] += 1
                except Exception:
                    pass
                group = []
            continue
        if line.startswith("$PGHP"):
            y, mo, d, h, mi, s, ms = (int(v) for v in line.split(",")[2:9])
            pghp_ms = int(datetime(y, mo, d, h, mi, s, ms * 1000, tzinfo=UTC).timestamp() * 1000)
    ours = Counter(
        (
            r["mmsi"],
            int(datetime.fromisoformat(r["time"].replace("Z", "+00:00")).timestamp() * 1000),
        )
        for r in result.records
    )
    assert ours and not (ours - want)  # every record's time is its $PGHP time
    first = datetime(2010, 6, 11, 11, 46, 10, tzinfo=UTC).timestamp() * 1000
    last = datetime(2010, 6, 11, 11, 46, 38, 873000, tzinfo=UTC).timestamp() * 1000
    assert first <= result.positions.time_ms.min() and result.positions.time_ms.max() <= last


def test_libais_tag_block_times_in_seconds():
    path = ais_corpus("libais") / "tagblock.nmea"
    lines = path.read_text().splitlines()
    want = []
    for line in lines:
        c = int(re.search(r"c:(\d+)", line).group(1))
        if ",1,1," in line:
            want.append(c * 1000)
    d = NmeaDecoder(fragment_expiry_s=86_400)  # satellite feed: times out of order by minutes
    for line in lines:
        d.feed(line)
    d.finish()
    assert sorted(d.take_positions().time_ms.tolist()) == sorted(want)
    assert d.take_statics().time_ms.tolist() == [1418169601000]


# ------------------------------------------------------------------ duplicates


def valid_position(msg) -> bool:
    return (
        msg.msg_type in (1, 2, 3, 18)
        and 100_000_000 <= msg.mmsi <= 999_999_999
        and msg.lat is not None
        and -90 <= msg.lat <= 90
        and -180 <= msg.lon <= 180
        and (msg.heading is None or 0 <= msg.heading < 360 or msg.heading == 511)
        and 0 <= msg.course <= 360
    )


def test_simpleais_duplicates_and_ships_per_minute():
    path: Path = ais_corpus("simpleais") / "sample.ais"
    lines = path.read_text().splitlines()
    messages = independent_messages(lines)
    assert len(messages) == 9471  # PROVENANCE.md
    # independent dedup: same payload within 10 s of its first reception
    first_seen: dict[str, int] = {}
    unique = []
    for sentences, t in messages:
        body = "".join(s.split(",")[5] for s in sentences)
        t0 = first_seen.get(body)
        if t0 is not None and abs(t - t0) <= 10_000:
            continue
        first_seen[body] = t
        unique.append((sentences, t))
    ships = defaultdict(set)
    reporting = defaultdict(set)  # PROVENANCE.md's count: any type 1, 2, 3, 18 report
    for sentences, t in unique:
        msg = pyais.decode(*sentences)
        if msg.msg_type in (1, 2, 3, 18):
            reporting[t // 60_000].add(msg.mmsi)
        if valid_position(msg):
            ships[t // 60_000].add(msg.mmsi)
    full = [len(v) for _, v in sorted(reporting.items())][1:-1]
    assert len(full) == 6 and all(182 <= n <= 192 for n in full)

    result = decode_paths([path])
    assert result.stats.messages == 9471
    assert result.stats.duplicates == len(messages) - len(unique) > 2000
    ours = result.positions.groupby(result.positions.time_ms // 60_000).mmsi.nunique().to_dict()
    assert ours == {k: len(v) for k, v in ships.items()}
    assert not result.positions.duplicated(["mmsi", "time_ms"]).any()
    assert math.isclose(result.stats.positions, len(result.positions))


# ------------------------------------------------------------------ the two decoders


def _nmea_files() -> list[Path]:
    from tests.conftest import SHARED_AIS

    skip = (".md", ".csv", ".gpkg", ".jsonl", ".json", ".chk")
    if not SHARED_AIS.is_dir():
        return []
    return sorted(p for p in SHARED_AIS.rglob("*") if p.is_file() and not p.name.endswith(skip))


def test_fast_and_pyais_decoders_give_byte_identical_decode_output_on_every_corpus(tmp_path):
    """``deci decode --decoder fast`` and ``--decoder pyais`` on every NMEA file of the corpora: the same bytes."""
    from tests.unit.test_decode_cli import deci

    files = _nmea_files()
    if not files:
        pytest.skip("real AIS corpora absent (set DECI_SHARED_AIS)")
    out = {}
    for decoder in ("fast", "pyais"):
        stats = tmp_path / f"{decoder}.json"
        proc = deci(*map(str, files), "--decoder", decoder, "--stats", str(stats))
        assert proc.returncode == 0, proc.stderr.decode()
        out[decoder] = (proc.stdout, stats.read_bytes())
    assert out["fast"] == out["pyais"]
    assert out["fast"][0].count(b"\n") > 10_000  # every corpus was read


@pytest.mark.slow
@pytest.mark.parametrize("records", [True, False])
def test_fast_and_pyais_decoders_agree_file_by_file(records):
    """Each file alone (its own batches): records, counts, frames and per-minute counts."""
    import pandas as pd

    files = _nmea_files()
    if not files:
        pytest.skip("real AIS corpora absent (set DECI_SHARED_AIS)")
    for path in files:
        fast = decode_paths([path], records=records, decoder="fast")
        ref = decode_paths([path], records=records, decoder="pyais")
        assert [record_to_json(r) for r in fast.records] == [record_to_json(r) for r in ref.records], path
        assert fast.stats == ref.stats, path
        for name in ("positions", "statics", "minute_stats"):
            pd.testing.assert_frame_equal(getattr(fast, name), getattr(ref, name), check_exact=True, obj=str(path))
