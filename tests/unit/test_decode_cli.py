"""`deci decode`, run as a real process (``python -m service decode``) on real files."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

from tests.conftest import ais_corpus
from tests.integration.test_decode_corpora import independent_messages

PROJECT_ROOT = Path(__file__).resolve().parents[2]
KEYS = [
    "kind", "mmsi", "msg_type", "time", "lat", "lon", "sog_knots", "cog_deg", "heading_deg", "nav_status",
    "ship_class", "name", "ship_type", "to_bow_m", "to_stern_m", "to_port_m", "to_starboard_m", "length_m",
]  # fmt: skip


def deci(
    *args: str, stdin: bytes | None = None, env: dict | None = None
) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(
        [sys.executable, "-m", "service", "decode", *args],
        input=stdin,
        capture_output=True,
        timeout=120,
        cwd=PROJECT_ROOT,
        check=False,
        env=env,
    )


def records(proc: subprocess.CompletedProcess[bytes]) -> list[dict]:
    assert proc.returncode == 0, proc.stderr.decode()
    return [json.loads(line) for line in proc.stdout.decode().splitlines()]


def test_decode_a_real_file_with_stats(tmp_path):
    path = ais_corpus("simpleais") / "sample.ais"
    stats_path = tmp_path / "stats.json"
    out = records(deci(str(path), "--stats", str(stats_path)))
    stats = json.loads(stats_path.read_text())
    assert {"messages", "positions", "statics", "rejected", "duplicates", "ignored"} <= set(stats)
    assert stats["messages"] == 9471  # PROVENANCE.md: 10,000 sentences, 9,471 messages
    kinds = Counter(r["kind"] for r in out)
    assert kinds == {"position": stats["positions"], "static": stats["statics"]}
    assert all(list(r) == KEYS for r in out)
    assert all(r["time"].startswith("2016-01-10T23:") and r["time"].endswith("Z") for r in out)
    assert all(r["ship_class"] in ("A", "B") for r in out)
    # every message is a duplicate, an ignored type, a reject or at least one record
    message_rejects = sum(n for k, n in stats["rejected"].items() if k != "orphan_fragment")
    assert stats["messages"] <= (
        stats["duplicates"] + sum(stats["ignored"].values()) + message_rejects + len(out)
    )
    # duplicates removed: no ship has two reports at one time
    positions = [r for r in out if r["kind"] == "position"]
    assert len({(r["mmsi"], r["time"]) for r in positions}) == len(positions)
    # positions valid, not-available as null
    assert all(-90 <= r["lat"] <= 90 and -180 <= r["lon"] <= 180 for r in positions)
    assert all(r["heading_deg"] is None or 0 <= r["heading_deg"] < 360 for r in positions)


def test_decode_stdin_and_compressed_file_agree(tmp_path):
    raw = (ais_corpus("gpsd") / "sample.aivdm").read_bytes()
    packed = tmp_path / "sample.aivdm.gz"
    packed.write_bytes(gzip.compress(raw))
    from_stdin = records(deci("-", stdin=raw))
    from_gz = records(deci(str(packed)))
    assert from_stdin == from_gz and from_stdin
    assert all(r["time"] is None for r in from_stdin)  # the file carries no time


def test_keep_rejects_writes_each_reject_with_its_reason(tmp_path):
    path = ais_corpus("dma_aislib") / "small_cb_example.txt"
    kept = tmp_path / "rejects.jsonl"
    stats_path = tmp_path / "stats.json"
    proc = deci(str(path), "--keep-rejects", str(kept), "--stats", str(stats_path))
    assert proc.returncode == 0, proc.stderr.decode()
    rows = [json.loads(line) for line in kept.read_text().splitlines()]
    stats = json.loads(stats_path.read_text())
    assert Counter(r["reason"] for r in rows) == stats["rejected"]
    assert {r["input"].strip() for r in rows if r["reason"] == "not_ais"} == {"$PFOO,INVALID"}
    assert all(r["source"] == str(path) for r in rows)


def test_config_sets_the_dedup_window(tmp_path):
    path = ais_corpus("simpleais") / "sample.ais"
    cfg = tmp_path / "deci.toml"
    cfg.write_text("[snapshot]\ndedup_window_s = 0\n")
    default_stats, zero_stats = tmp_path / "a.json", tmp_path / "b.json"
    records(deci(str(path), "--stats", str(default_stats)))
    records(deci(str(path), "--stats", str(zero_stats), "--config", str(cfg)))
    default, zero = json.loads(default_stats.read_text()), json.loads(zero_stats.read_text())
    # independent: with a 0 s window only the same payload at the same millisecond is a duplicate
    heard = Counter(
        (t, "".join(s.split(",")[5] for s in sentences))
        for sentences, t in independent_messages(path.read_text().splitlines())
    )
    assert zero["duplicates"] == sum(n - 1 for n in heard.values())
    assert zero["duplicates"] < default["duplicates"]
    assert zero["messages"] == default["messages"]


def test_missing_file_is_an_error_naming_the_path(tmp_path):
    missing = tmp_path / "nope.nmea"
    proc = deci(str(missing))
    assert proc.returncode == 2
    assert str(missing) in proc.stderr.decode() and "Traceback" not in proc.stderr.decode()


def test_help_names_the_output_keys():
    proc = subprocess.run(
        [sys.executable, "-m", "service", "decode", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=PROJECT_ROOT,
        check=False,
    )
    assert proc.returncode == 0
    for word in ("--stats", "--keep-rejects", "--config", "sog_knots", "length_m", "stdin"):
        assert word in proc.stdout


def test_decoder_option_gives_the_same_bytes_with_either_decoder(tmp_path):
    from ingest.simulate import simulate

    path = tmp_path / "sim.nmea"
    path.write_text("\n".join(line for _, line in simulate((15.45, 37.9, 15.8, 38.35), ships=20, seed=5,
                                                           start_ms=1_700_000_000_000, duration_s=600)) + "\n")
    out = {}
    for decoder in ("fast", "pyais"):
        stats = tmp_path / f"{decoder}.json"
        proc = deci(str(path), "--decoder", decoder, "--stats", str(stats))
        out[decoder] = (records(proc), proc.stdout, stats.read_text())
    assert out["fast"][1] == out["pyais"][1] and out["fast"][2] == out["pyais"][2]
    assert sum(r["kind"] == "static" for r in out["fast"][0]) > 0  # type 5 and 24 went through both
    assert deci(str(path), "--decoder", "numpy").returncode != 0
