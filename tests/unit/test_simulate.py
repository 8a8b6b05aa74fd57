"""The traffic simulator, checked by decoding its output with pyais directly (not with our decoder)."""

from __future__ import annotations

import gzip
import itertools
import json
import os
import re
import statistics
import subprocess
import sys
import time
import tracemalloc
from collections import Counter, defaultdict
from datetime import UTC, datetime
from functools import reduce

import pyais
import pytest

from ingest.errors import InputError
from ingest.simulate import simulate

MESSINA = (15.45, 37.90, 15.80, 38.35)
SOCAL = (-121.5, 32.0, -117.0, 34.6)
START_MS = 1_700_000_000_000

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
    return list(simulate(MESSINA, ships=30, seed=7, start_ms=START_MS, duration_s=3600))


def test_every_line_has_valid_checksums_and_a_tag_block_time(hour_of_messina):
    assert len(hour_of_messina) > 5000
    times = [t for t, _ in hour_of_messina]
    assert times == sorted(times)
    assert START_MS <= times[0] and times[-1] < START_MS + 3600_000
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
    # and they spread over the area, not a corner of it
    lons = [m["lon"] for m in positions]
    assert max(lons) - min(lons) > 0.5 * (lon1 - lon0)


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
