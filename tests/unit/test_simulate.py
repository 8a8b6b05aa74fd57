"""The traffic simulator, checked by decoding its output with pyais directly (not with our decoder).

The day-long checks measure the decoded traffic against the physical assumptions the module
states (ITU-R M.1371 rates, GPS noise of a few metres, berths side by side, tugs and pilots
alongside, the Messina ferry timetable); the expected values are written out here from those
assumptions, not imported from the simulator.
"""

from __future__ import annotations

import gzip
import itertools
import json
import math
import os
import random
import re
import statistics
import subprocess
import sys
import time
import tracemalloc
from collections import Counter, defaultdict
from datetime import UTC, date, datetime
from functools import reduce
from zoneinfo import ZoneInfo

import pyais
import pytest

from ingest.errors import InputError
from ingest.simulate import position_sentence, simulate

MESSINA = (15.45, 37.90, 15.80, 38.35)
SOCAL = (-121.5, 32.0, -117.0, 34.6)
START_MS = 1_700_000_000_000                       # 2023-11-14 22:13 UTC, a Tuesday night
SUMMER_MS = int(datetime(2024, 7, 10, 9, 0, tzinfo=UTC).timestamp() * 1000)   # a Wednesday morning
DAY_MS = int(datetime(2024, 7, 10, tzinfo=UTC).timestamp() * 1000)            # the whole Wednesday

TAGGED = re.compile(r"^\\(?P<tag>[^*\\]*)\*(?P<tagsum>[0-9A-F]{2})\\(?P<sentence>!(?P<body>[^*]*)\*(?P<sum>[0-9A-F]{2}))$")


def xor(text: str) -> int:
    return reduce(lambda a, b: a ^ b, text.encode(), 0)


def parse(line: str) -> dict | None:
    """Split a tagged line and check both checksums; None for anything else (junk)."""
    m = TAGGED.match(line)
    if m is None or xor(m["tag"]) != int(m["tagsum"], 16) or xor(m["body"]) != int(m["sum"], 16):
        return None
    fields = dict(kv.split(":", 1) for kv in m["tag"].split(","))
    parts = m["body"].split(",")
    return {
        "source": fields["s"], "c": int(fields["c"]), "sentence": m["sentence"], "talker": parts[0][:2],
        "count": int(parts[1]), "index": int(parts[2]), "seq": parts[3], "channel": parts[4], "payload": parts[5],
    }


def decode_all(lines: list[tuple[int, str]]) -> list[dict]:
    """Decode the original (AI) sentences with pyais, joining the two parts of message 5."""
    out, pending = [], {}
    for t_ms, line in lines:
        p = parse(line)
        if p is None or p["talker"] != "AI":
            continue
        if p["count"] == 1:
            msg = pyais.decode(p["sentence"]).asdict()
        else:
            key = (p["seq"], p["channel"])
            if p["index"] < p["count"]:
                pending[key] = p["sentence"]
                continue
            msg = pyais.decode(pending.pop(key), p["sentence"]).asdict()
        msg["c"] = p["c"]
        msg["time_ms"] = t_ms
        out.append(msg)
    return out


def expected_interval_s(ship_class: str, sog: float, status: int | None) -> float:
    """ITU-R M.1371 nominal rates as docs/method.md §5 states them (written out here on purpose)."""
    if ship_class == "B":
        return 30.0 if sog > 2 else 180.0
    if status in (1, 5) and sog <= 3:
        return 180.0
    return 10.0 if sog <= 14 else 6.0 if sog <= 23 else 2.0


@pytest.fixture(scope="module")
def hour_of_messina() -> list[tuple[int, str]]:
    """A summer weekday morning: every kind of traffic (class B leisure craft only sail then)."""
    return list(simulate(MESSINA, ships=30, seed=7, start_ms=SUMMER_MS, duration_s=3600))


def test_every_line_has_valid_checksums_and_a_tag_block_time(hour_of_messina):
    assert len(hour_of_messina) > 3000
    times = [t for t, _ in hour_of_messina]
    assert times == sorted(times)
    assert SUMMER_MS <= times[0] and times[-1] < SUMMER_MS + 3600_000
    for t_ms, line in hour_of_messina:
        p = parse(line)
        assert p is not None, line
        assert p["source"] == "deci-sim"
        assert p["c"] == t_ms // 1000
        assert p["talker"] == "AI" and p["channel"] in "AB"


@pytest.mark.parametrize("bbox", [MESSINA, SOCAL, (15.0, 38.0, 15.01, 38.005)], ids=["messina", "socal", "harbour"])
def test_positions_lie_inside_the_area(bbox):
    lines = list(simulate(bbox, ships=40, seed=3, start_ms=START_MS, duration_s=1800))
    positions = [m for m in decode_all(lines) if m["msg_type"] in (1, 3, 18)]
    assert len(positions) > 1000
    lon0, lat0, lon1, lat1 = bbox
    outside = [m for m in positions if not (lon0 <= m["lon"] <= lon1 and lat0 <= m["lat"] <= lat1)]
    assert outside == []
    # and they spread along the area's long axis (the lane runs through it), not in a corner
    coslat = math.cos(math.radians((lat0 + lat1) / 2))
    width_m, height_m = (lon1 - lon0) * coslat, lat1 - lat0
    along = [m["lon"] for m in positions] if width_m >= height_m else [m["lat"] for m in positions]
    extent = (lon1 - lon0) if width_m >= height_m else (lat1 - lat0)
    assert max(along) - min(along) > 0.5 * extent


def test_report_intervals_follow_the_itu_rates(hour_of_messina):
    msgs = decode_all(hour_of_messina)
    reports = defaultdict(list)
    for m in msgs:
        if m["msg_type"] in (1, 3):
            reports[m["mmsi"]].append((m["time_ms"], "A", m["speed"], m["status"]))
        elif m["msg_type"] == 18:
            reports[m["mmsi"]].append((m["time_ms"], "B", m["speed"], None))
    gaps = defaultdict(list)   # (mmsi, expected interval) -> gaps between reports in that regime
    for mmsi, seq in reports.items():
        for (t1, cls, sog1, st1), (t2, _, sog2, st2) in itertools.pairwise(seq):
            e1, e2 = expected_interval_s(cls, sog1, st1), expected_interval_s(cls, sog2, st2)
            if e1 == e2:
                gaps[(mmsi, e1)].append((t2 - t1) / 1000.0)
    seen_rates = Counter()
    for (mmsi, expected), values in gaps.items():
        if len(values) < 3:
            continue
        seen_rates[expected] += 1
        median = statistics.median(values)
        assert abs(median - expected) <= 0.03 * expected, (mmsi, expected, median)
        # no report comes much earlier than its rate allows (the ferry's departure report aside)
        assert sum(v < 0.9 * expected for v in values) <= 1, (mmsi, expected, sorted(values)[:5])
    # the traffic exercises every class A rate and the class B one
    assert {10.0, 6.0, 180.0, 30.0} <= set(seen_rates), seen_rates


def test_same_times_measured_from_the_tag_block(hour_of_messina):
    """What a receiver sees (``c:`` whole seconds) gives the same intervals within a second."""
    by_ship = defaultdict(list)
    for m in decode_all(hour_of_messina):
        if m["msg_type"] in (1, 3):
            by_ship[m["mmsi"]].append((m["c"], expected_interval_s("A", m["speed"], m["status"])))
    checked = 0
    for seq in by_ship.values():
        steady = [(b[0] - a[0]) for a, b in itertools.pairwise(seq) if a[1] == b[1] == 10.0]
        if len(steady) >= 20:
            assert abs(statistics.mean(steady) - 10.0) < 0.5
            checked += 1
    assert checked >= 5


def test_static_messages_carry_lengths_for_every_ship(hour_of_messina):
    msgs = decode_all(hour_of_messina)
    first_seen, last_seen, cls = {}, {}, {}
    for m in msgs:
        if m["msg_type"] in (1, 3, 18):
            first_seen.setdefault(m["mmsi"], m["time_ms"])
            last_seen[m["mmsi"]] = m["time_ms"]
            cls[m["mmsi"]] = "B" if m["msg_type"] == 18 else "A"
    length5 = {m["mmsi"]: m["to_bow"] + m["to_stern"] for m in msgs if m["msg_type"] == 5}
    part_a = {m["mmsi"]: m["shipname"] for m in msgs if m["msg_type"] == 24 and m["partno"] == 0}
    length24 = {m["mmsi"]: m["to_bow"] + m["to_stern"] for m in msgs if m["msg_type"] == 24 and m["partno"] == 1}
    assert length5 and length24 and part_a
    # a ship seen for more than the 6-minute static interval (plus part B's delay) sent its static data
    long_present = [s for s in first_seen if last_seen[s] - first_seen[s] > 380_000]
    assert len(long_present) >= 20
    for mmsi in long_present:
        if cls[mmsi] == "A":
            assert length5.get(mmsi, 0) > 0, mmsi
        else:
            assert mmsi in part_a and length24.get(mmsi, 0) > 0, mmsi
    assert all(5 <= n <= 511 + 511 for n in (*length5.values(), *length24.values()))
    # class A ships are big, class B small
    assert statistics.median(length5.values()) > 60 > statistics.median(length24.values())
    # message 5 repeats every 6 minutes
    per_ship = Counter(m["mmsi"] for m in msgs if m["msg_type"] == 5)
    assert max(per_ship.values()) in (10, 11)


def test_class_a_and_b_both_present_and_type_3_sometimes(hour_of_messina):
    types = Counter(m["msg_type"] for m in decode_all(hour_of_messina))
    assert types[1] > 5 * types[3] > 0
    assert types[18] > 0 and types[5] > 0 and types[24] > 0
    ships_a = {m["mmsi"] for m in decode_all(hour_of_messina) if m["msg_type"] in (1, 3)}
    ships_b = {m["mmsi"] for m in decode_all(hour_of_messina) if m["msg_type"] == 18}
    assert ships_a.isdisjoint(ships_b)
    assert len(ships_b) >= 3 and len(ships_a) >= 4 * len(ships_b) / 2
    assert all(100_000_000 <= s <= 999_999_999 for s in ships_a | ships_b)


def test_ships_enter_and_leave_while_the_count_stays_near_the_target():
    lines = list(simulate(MESSINA, ships=12, seed=5, start_ms=START_MS, duration_s=6 * 3600))
    positions = [m for m in decode_all(lines) if m["msg_type"] in (1, 3, 18)]
    mmsis = {m["mmsi"] for m in positions}
    assert len(mmsis) > 2 * 12      # ships left and new ones came
    per_window = defaultdict(set)   # 10-minute windows: every ship reports at least every 180 s
    for m in positions:
        per_window[(m["time_ms"] - START_MS) // 600_000].add(m["mmsi"])
    counts = [len(s) for s in per_window.values()]
    assert len(counts) == 36
    assert 8 <= statistics.median(counts) <= 18
    assert min(counts) >= 4


def test_duplicates_come_as_asked_from_another_station():
    lines = list(simulate(MESSINA, ships=30, seed=2, start_ms=START_MS, duration_s=1800, duplicates=0.2))
    parsed = [(t, parse(line)) for t, line in lines]
    assert all(p is not None for _, p in parsed)
    originals = [(t, p) for t, p in parsed if p["talker"] == "AI"]
    copies = [(t, p) for t, p in parsed if p["talker"] == "AB"]
    assert abs(len(copies) / len(originals) - 0.2) < 0.03
    # every copy repeats an original's payload, from the other source, 2-40 ms later
    first_heard = {}
    for t, p in originals:
        first_heard.setdefault(p["payload"], []).append(t)
    for t, p in copies:
        assert p["source"] == "deci-sim-2"
        assert any(0 < t - t0 <= 40 for t0 in first_heard[p["payload"]]), p
    no_dupes = list(simulate(MESSINA, ships=30, seed=2, start_ms=START_MS, duration_s=600))
    assert all(parse(line)["talker"] == "AI" for _, line in no_dupes)


def test_garbage_lines_are_mixed_in_and_the_rest_stays_valid():
    lines = list(simulate(MESSINA, ships=30, seed=4, start_ms=START_MS, duration_s=1800, garbage=0.05))
    bad = [line for _, line in lines if parse(line) is None]
    good = len(lines) - len(bad)
    assert 0.03 < len(bad) / good < 0.07
    assert any(line.startswith("$GP") for line in bad)
    decoded = decode_all(lines)   # the valid lines still decode
    assert len(decoded) > 0.9 * good


def test_same_seed_same_traffic_other_seed_other_traffic():
    def take(seed, n=3000):
        return list(itertools.islice(simulate(MESSINA, ships=20, seed=seed, start_ms=START_MS, duplicates=0.1,
                                              garbage=0.01), n))
    assert take(11) == take(11)
    assert take(11) != take(12)


def test_endless_stream_keeps_memory_flat():
    stream = simulate(MESSINA, ships=30, seed=1, start_ms=START_MS, duplicates=0.1)   # no duration: endless
    tracemalloc.start()
    try:
        for _ in itertools.islice(stream, 2_000):
            pass
        early, _ = tracemalloc.get_traced_memory()
        for _ in itertools.islice(stream, 8_000):
            pass
        late, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert late - early < 200_000, (early, late)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"area_bbox": (15.8, 37.9, 15.4, 38.3)}, "area_bbox"),
        ({"area_bbox": "messina"}, "area_bbox"),
        ({"ships": 0}, "ships"),
        ({"duplicates": 1.5}, "duplicates"),
        ({"garbage": -0.1}, "garbage"),
        ({"duration_s": -5}, "duration_s"),
    ],
)
def test_bad_arguments_name_the_parameter(kwargs, word):
    args = {"area_bbox": MESSINA, "start_ms": START_MS, **kwargs}
    with pytest.raises(InputError, match=word):
        simulate(args.pop("area_bbox"), **args)


# ----------------------------------------------------------------------------- deci simulate, as a real process

SOLENT_GEOJSON_BBOX = (-1.60, 50.50, -0.70, 50.95)   # config/areas/solent.geojson, read by eye


def deci(*args: str, cwd, timeout_s: float = 60) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DECI_")}
    return subprocess.run([sys.executable, "-m", "service", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout_s)


def test_deci_simulate_writes_a_file_equal_to_the_library_stream(tmp_path):
    out = tmp_path / "sub" / "messina.nmea"
    done = deci("simulate", "--start", "2024-05-01T00:00", "--minutes", "10", "--speed", "0", "--ships", "12",
                "--seed", "3", "--duplicates", "0.1", "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    assert "lines for messina" in done.stderr and "lines/s" in done.stderr
    written = out.read_text().splitlines()
    start_ms = int(datetime(2024, 5, 1, tzinfo=UTC).timestamp() * 1000)
    expected = [line for _, line in simulate(MESSINA, ships=12, seed=3, start_ms=start_ms, duration_s=600,
                                             duplicates=0.1)]
    assert written == expected
    times = [parse(line)["c"] for line in written]
    assert start_ms // 1000 <= min(times) and max(times) < start_ms // 1000 + 600


def test_deci_simulate_geojson_area_to_compressed_file(tmp_path):
    out = tmp_path / "solent.nmea.gz"
    done = deci("simulate", "--area", "solent", "--start", "2016-01-12T10:00:00Z", "--minutes", "20",
                "--speed", "0", "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    with gzip.open(out, "rt") as f:
        lines = [(0, line.rstrip("\n")) for line in f]
    positions = [m for m in decode_all(lines) if m["msg_type"] in (1, 3, 18)]
    assert len(positions) > 500
    lon0, lat0, lon1, lat1 = SOLENT_GEOJSON_BBOX
    assert all(lon0 <= m["lon"] <= lon1 and lat0 <= m["lat"] <= lat1 for m in positions)


def test_deci_simulate_takes_defaults_from_the_config_and_writes_stdout(tmp_path):
    (tmp_path / "shape.json").write_text(json.dumps({
        "type": "FeatureCollection",
        "features": [{"type": "Feature", "properties": {},
                      "geometry": {"type": "MultiPolygon", "coordinates": [
                          [[[10.0, 43.0], [10.2, 43.0], [10.2, 43.1], [10.0, 43.0]]],
                          [[[10.1, 43.1], [10.4, 43.2], [10.3, 43.3], [10.1, 43.1]]]]}}],
    }))
    (tmp_path / "c.toml").write_text(
        '[simulate]\nships = 5\nseed = 9\nspeed = 0\n\n'
        '[[areas]]\nname = "livorno"\ngeojson = "shape.json"\n'
    )
    done = deci("simulate", "--config", "c.toml", "--start", "2024-01-01T00:00", "--end", "2024-01-01T00:05",
                "--quiet", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    start_ms = int(datetime(2024, 1, 1, tzinfo=UTC).timestamp() * 1000)
    expected = [line for _, line in simulate((10.0, 43.0, 10.4, 43.3), ships=5, seed=9, start_ms=start_ms,
                                             duration_s=300)]
    assert done.stdout.splitlines() == expected


def test_simulate_reads_geojson_as_the_worker_does(tmp_path):
    from ingest.errors import ConfigError
    from service.commands.simulate import geojson_bbox

    ring = [[10.0, 43.0], [10.2, 43.0], [10.3, 43.4], [10.0, 43.0]]
    hole = [[10.1, 43.05], [10.15, 43.05], [10.15, 43.1], [10.1, 43.05]]
    shape = tmp_path / "shape.json"
    shape.write_text(json.dumps({"type": "Feature", "properties": {},
                                 "geometry": {"type": "Polygon", "coordinates": [ring, hole]}}))
    lons, lats = zip(*ring, strict=True)
    assert geojson_bbox(shape, "livorno") == (min(lons), min(lats), max(lons), max(lats))
    # two areas in one file: refused, as the worker refuses them, with the fix and the area named
    shape.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}}] * 2}))
    with pytest.raises(ConfigError, match="'livorno'.*exactly one Polygon"):
        geojson_bbox(shape, "livorno")
    with pytest.raises(ConfigError, match="not found.*relative to the config file"):
        geojson_bbox(tmp_path / "nope.json", "livorno")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--area", "atlantis"], "unknown area 'atlantis'; configured areas: messina"),
        (["--end", "2024-01-01T00:00"], "--end needs --start"),
        (["--start", "yesterday", "--minutes", "1"], "not an ISO 8601 time"),
        (["--start", "2024-01-02", "--end", "2024-01-01"], "must be after --start"),
        (["--minutes", "1", "--speed", "-1"], "--speed must be >= 0"),
        (["--minutes", "1", "--duplicates", "2"], "duplicates must be a fraction"),
        (["--minutes", "1", "--tcp-listen", "nohost"], "HOST:PORT"),
    ],
)
def test_deci_simulate_errors_say_the_fix(tmp_path, args, message):
    done = deci("simulate", *args, cwd=tmp_path)
    assert done.returncode == 2
    assert message in done.stderr
    assert "Traceback" not in done.stderr


def test_deci_simulate_paces_output_at_the_asked_speed(tmp_path):
    t0 = time.monotonic()
    done = deci("simulate", "--start", "2024-05-01T00:00", "--minutes", "1", "--speed", "60", "--quiet",
                cwd=tmp_path)
    elapsed = time.monotonic() - t0
    assert done.returncode == 0, done.stderr
    first, last = parse(done.stdout.splitlines()[0])["c"], parse(done.stdout.splitlines()[-1])["c"]
    assert last - first >= 55
    assert 0.8 <= elapsed <= 10   # about 1 s of pacing plus the interpreter's start


# ----------------------------------------------------------------------------- a simulated day against the assumptions

ROME = ZoneInfo("Europe/Rome")
MESSINA_TERMINAL = (15.5640, 38.2050)   # Rada San Francesco (Caronte & Tourist)
VILLA_TERMINAL = (15.6355, 38.2175)     # Villa San Giovanni
SHIPS = 30


def metres(lon0: float, lat0: float, lon1: float, lat1: float) -> float:
    """Equirectangular distance in metres (fine at the scale of a strait)."""
    k = 111_194.9
    return math.hypot((lon1 - lon0) * k * math.cos(math.radians((lat0 + lat1) / 2)), (lat1 - lat0) * k)


@pytest.fixture(scope="module")
def day_of_messina() -> dict:
    """One summer Wednesday of Messina, decoded with pyais; positions, lengths and per-minute snapshots."""
    lines = list(simulate(MESSINA, ships=SHIPS, seed=5, start_ms=DAY_MS, duration_s=86_400))
    msgs = decode_all(lines)
    positions = [m for m in msgs if m["msg_type"] in (1, 3, 18)]
    for m in positions:
        m["cls"] = "B" if m["msg_type"] == 18 else "A"
    lengths = {m["mmsi"]: m["to_bow"] + m["to_stern"] for m in msgs
               if m["msg_type"] == 5 or (m["msg_type"] == 24 and m["partno"] == 1)}
    types = {m["mmsi"]: m["ship_type"] for m in msgs if m["msg_type"] == 5 or (m["msg_type"] == 24 and m["partno"] == 1)}
    minutes: dict[int, dict[int, dict]] = defaultdict(dict)     # the thesis's snapshot: last report in the minute
    for m in positions:
        minutes[(m["time_ms"] - DAY_MS) // 60_000][m["mmsi"]] = m
    by_ship = defaultdict(list)
    for m in positions:
        by_ship[m["mmsi"]].append(m)
    return {"lines": lines, "positions": positions, "lengths": lengths, "types": types, "minutes": minutes,
            "by_ship": by_ship}


def test_a_day_is_fast_and_deterministic_for_a_seed(day_of_messina):
    t0 = time.perf_counter()
    again = list(simulate(MESSINA, ships=SHIPS, seed=5, start_ms=DAY_MS, duration_s=86_400))
    elapsed = time.perf_counter() - t0
    assert again == day_of_messina["lines"]
    assert elapsed < 60        # seconds on a loaded 2-core machine; about 5 s on an idle one
    other = list(itertools.islice(simulate(MESSINA, ships=SHIPS, seed=6, start_ms=DAY_MS), 5000))
    assert other != again[:5000]


def test_position_encoder_is_bit_identical_to_pyais():
    rng = random.Random(3)
    for _ in range(3000):
        msg_type = rng.choice((1, 3, 18))
        fields = {"msg_type": msg_type, "mmsi": rng.randint(100_000_000, 999_999_999),
                  "speed": round(rng.uniform(0, 102.2), 1), "accuracy": rng.randint(0, 1),
                  "lon": rng.uniform(-180, 180), "lat": rng.uniform(-90, 90),
                  "course": round(rng.uniform(0, 359.9), 1), "heading": rng.choice((511, rng.randint(0, 359))),
                  "second": rng.randint(0, 59)}
        status = rng.randint(0, 15)
        channel = rng.choice("AB")
        ours = position_sentence(**fields, status=status, channel=channel)
        extra = {"cs": 1, "display": 0, "dsc": 1, "band": 1, "msg22": 1} if msg_type == 18 else {"status": status,
                                                                                                  "turn": 0}
        assert [ours] == pyais.encode_dict({**fields, **extra}, talker_id="AI", sentence_type="VDM",
                                           radio_channel=channel)


def test_report_rates_per_nav_status_follow_itu(day_of_messina):
    """Median gap between consecutive reports in one regime = the ITU rate of that regime, per status."""
    gaps = defaultdict(list)      # (class, status, expected) -> gaps
    for seq in day_of_messina["by_ship"].values():
        for a, b in itertools.pairwise(seq):
            status_a, status_b = (a.get("status"), b.get("status")) if a["cls"] == "A" else (None, None)
            ea = expected_interval_s(a["cls"], a["speed"], status_a)
            eb = expected_interval_s(b["cls"], b["speed"], status_b)
            if ea == eb and status_a == status_b:
                gaps[(a["cls"], int(status_a) if status_a is not None else None, ea)].append(
                    (b["time_ms"] - a["time_ms"]) / 1000)
    seen = set()
    for (cls, status, expected), values in gaps.items():
        if len(values) < 20:
            continue
        seen.add((cls, status, expected))
        assert abs(statistics.median(values) - expected) <= 0.03 * expected, (cls, status, expected)
    # moored and at anchor: 3 minutes; under way: 10 s and 6 s; class B still and moving
    assert {("A", 5, 180.0), ("A", 1, 180.0), ("A", 0, 10.0), ("A", 0, 6.0), ("B", None, 30.0),
            ("B", None, 180.0)} <= seen, seen


def test_most_ships_are_still_with_gps_jitter(day_of_messina):
    """Berthed, anchored and marina shares (40 + 12 + 5 %) make most ships still; still ships jitter."""
    windows = defaultdict(lambda: defaultdict(list))     # 10-minute window -> ship -> SOGs
    for m in day_of_messina["positions"]:
        windows[(m["time_ms"] - DAY_MS) // 600_000][m["mmsi"]].append(m["speed"])
    still_share = statistics.mean(
        sum(max(v) <= 0.5 for v in w.values()) / len(w) for w in windows.values())
    assert 0.45 <= still_share <= 0.85, still_share
    present = statistics.mean(len(w) for w in windows.values())
    assert 0.7 * SHIPS <= present <= 1.6 * SHIPS, present
    # still reports: SOG 0.0-0.5 kn; position noise of a few metres (σ = 3 m per axis stated)
    moored = defaultdict(list)
    for m in day_of_messina["positions"]:
        if m["cls"] == "A" and m["status"] == 5:
            moored[m["mmsi"]].append(m)
    sds, zero_only = [], 0
    for seq in moored.values():
        assert all(0.0 <= m["speed"] <= 0.5 for m in seq)
        if len(seq) < 30:
            continue
        lat_sd_m = statistics.stdev(m["lat"] for m in seq) * 111_194.9
        sds.append(lat_sd_m)
        zero_only += all(m["speed"] == 0.0 for m in seq)
    assert len(sds) >= 8
    assert 2.0 <= statistics.median(sds) <= 4.5, sorted(sds)
    # about half the receivers filter a still ship's speed to 0.0, the rest report noise
    assert 0.15 <= zero_only / len(sds) <= 0.85
    assert any(0.0 < m["speed"] for seq in moored.values() for m in seq)


def test_ships_per_minute_follow_from_the_report_rates(day_of_messina):
    """A minute holds the ships that reported in it: all moving ships, about a third of the still ones."""
    windows = defaultdict(dict)       # 10-minute window -> ship -> expected reports per minute (<= 1)
    for m in day_of_messina["positions"]:
        status = m.get("status") if m["cls"] == "A" else None
        rate = min(1.0, 60.0 / expected_interval_s(m["cls"], m["speed"], status))
        windows[(m["time_ms"] - DAY_MS) // 600_000][m["mmsi"]] = rate
    expected = statistics.mean(sum(w.values()) for w in windows.values())
    measured = statistics.mean(len(s) for s in day_of_messina["minutes"].values())
    assert abs(measured - expected) <= 0.12 * expected, (measured, expected)
    assert len(day_of_messina["minutes"]) == 1440


def test_berths_side_by_side_tugs_and_pilots_alongside_ships_close(day_of_messina):
    lengths = day_of_messina["lengths"]
    types = day_of_messina["types"]
    # berthed ships: the nearest other berthed ship lies one berth away: berths are their design
    # ship's length + 10 % (at least 15 m), and a calling ship is 75-100 % of that length
    spots = {}
    for m in day_of_messina["positions"]:
        if m["cls"] == "A" and m.get("status") in (0, 5) and m["speed"] <= 0.5 and lengths.get(m["mmsi"], 0) >= 60 \
                and types.get(m["mmsi"]) not in (60, 69):
            spots[m["mmsi"]] = (m["lon"], m["lat"])
    quay = {s: p for s, p in spots.items()}
    checked = 0
    for s, (lon, lat) in quay.items():
        d, nearest = min((metres(lon, lat, *q), o) for o, q in quay.items() if o != s)
        if d < 1000:   # the ship at a quay (anchored ones lie far apart)
            bound = (lengths[s] + lengths[nearest]) / 2 / 0.75 * 1.1 + 15 + 20     # + GPS noise
            assert d <= bound, (s, d, bound)
            checked += 1
    assert checked >= 8
    # tugs (type 52) and pilot boats (type 50) run close alongside a bigger ship while moving
    alongside = defaultdict(int)
    close_share = []
    for snap in day_of_messina["minutes"].values():
        ships = list(snap.values())
        for m in ships:
            if types.get(m["mmsi"]) in (50, 52) and m["speed"] > 1:
                if any(o is not m and lengths.get(o["mmsi"], 0) >= 80 and o["speed"] > 0.2
                       and metres(m["lon"], m["lat"], o["lon"], o["lat"]) < 100 for o in ships):
                    alongside[types[m["mmsi"]]] += 1
        close_share.append(sum(
            any(o is not m and metres(m["lon"], m["lat"], o["lon"], o["lat"]) < 200 for o in ships)
            for m in ships) / len(ships))
    assert alongside[52] >= 20 and alongside[50] >= 5, dict(alongside)
    # berths, ferry slots and escorts put a good part of every minute's ships near another
    assert statistics.mean(close_share) >= 0.15


def departures(seq: list[dict], terminal: tuple[float, float]) -> list[int]:
    """Times of a ship's first report under way (SOG >= 2 kn) after lying at ``terminal``."""
    out = []
    for a, b in itertools.pairwise(seq):
        if a["speed"] <= 0.5 and b["speed"] >= 2 and metres(a["lon"], a["lat"], *terminal) < 150:
            out.append(b["time_ms"])
    return out


def test_ferries_keep_the_timetable(day_of_messina):
    """Every 20 min from each side 06:00-22:00 Rome time, every 40 min at night (the stated pattern)."""
    ferries = [s for s, t in day_of_messina["types"].items() if t in (60, 69)]
    from_messina, from_villa = [], []
    for s in ferries:
        seq = day_of_messina["by_ship"][s]
        from_messina += departures(seq, MESSINA_TERMINAL)
        from_villa += departures(seq, VILLA_TERMINAL)
    assert len(ferries) >= 4
    local = sorted(datetime.fromtimestamp(t / 1000, tz=ROME) for t in from_messina)
    day = [d for d in local if d.date() == date(2024, 7, 10)]
    for d in day:
        # the first report under way comes within a report interval of the timetable's minute
        assert d.minute % 20 == 0 and d.second <= 12, d
    daytime = {(d.hour, d.minute) for d in day if 6 <= d.hour < 22}
    assert daytime == {(h, m) for h in range(6, 22) for m in (0, 20, 40)}
    night = [d.hour * 60 + d.minute for d in day if not 6 <= d.hour < 22]
    assert all(m % 40 == 0 for m in night), night       # every 40 minutes at night
    assert len(night) >= 6
    # each ferry leaves Villa San Giovanni 40 minutes after it left Messina
    messina_slots = {t // 60_000 for t in from_messina}
    villa_slots = {t // 60_000 for t in from_villa}
    assert len(villa_slots) >= 0.9 * len(messina_slots)
    assert all(v - 40 in messina_slots for v in villa_slots if v - 40 >= min(messina_slots)), sorted(villa_slots)


def test_leisure_craft_sail_on_summer_days_more_at_weekends():
    def moving_class_b(start: datetime) -> int:
        lines = list(simulate(MESSINA, ships=SHIPS, seed=2, start_ms=int(start.timestamp() * 1000), duration_s=3600))
        return len({m["mmsi"] for m in decode_all(lines) if m["msg_type"] == 18 and m["speed"] > 2})

    summer_saturday = moving_class_b(datetime(2024, 7, 13, 11, tzinfo=UTC))
    summer_wednesday = moving_class_b(datetime(2024, 7, 10, 11, tzinfo=UTC))
    summer_night = moving_class_b(datetime(2024, 7, 10, 1, tzinfo=UTC))
    winter_noon = moving_class_b(datetime(2024, 1, 10, 11, tzinfo=UTC))
    assert summer_saturday > summer_wednesday >= 3
    assert summer_night <= 2 and winter_noon <= 2


def test_layout_follows_the_geometry_of_other_areas():
    """A wide area has its quay on the south side, a tall one on the west side."""
    for bbox, axis in (((-1.60, 50.50, -0.70, 50.95), "lat"), ((10.0, 42.0, 10.3, 42.8), "lon")):
        lines = list(simulate(bbox, ships=20, seed=1, start_ms=SUMMER_MS, duration_s=1800))
        still = [m for m in decode_all(lines) if m["msg_type"] in (1, 3) and m["status"] == 5]
        assert len(still) >= 10
        lo, hi = (bbox[1], bbox[3]) if axis == "lat" else (bbox[0], bbox[2])
        share_low = sum(m[axis] < (lo + hi) / 2 for m in still) / len(still)
        assert share_low >= 0.8, (bbox, share_low)
