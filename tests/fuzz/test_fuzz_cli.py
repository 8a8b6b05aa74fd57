"""The long-run command on a small count: the summary it prints, crash files and their replay."""

from __future__ import annotations

import gzip
import io
import json
import random
import re
from collections import Counter
from pathlib import Path

from tests.fuzz.__main__ import case_rng, main, parse_shares, schedule
from tests.fuzz.draw import RandomDraw
from tests.fuzz.export_cases import ExportCase
from tests.fuzz.targets import TARGETS, dump_case, load_case


def test_a_short_run_checks_every_target_and_prints_counts_per_target_and_reason(tmp_path: Path, capsys) -> None:
    status = main(["--count", "48", "--share", "nmea=5,nmea_file=1,csv=1,parquet=1",
                   "--crash-dir", str(tmp_path / "crashes")])
    out = capsys.readouterr().out
    assert status == 0, out
    assert re.search(r"fuzz: 48 inputs checked in [\d.,]+ s \([\d,]+ inputs/s, 1 job\(s\)\), seed 0, no failure",
                     out)
    counts = {m[0]: int(m[1].replace(",", "")) for m in re.findall(r"^  (\w+): ([\d,]+) inputs", out, re.M)}
    assert counts == {"nmea": 30, "nmea_file": 6, "csv": 6, "parquet": 6}
    assert re.search(r"^    (not_ais|bad_checksum|orphan_fragment): [\d,]+$", out, re.M)
    assert not (tmp_path / "crashes").exists()


def test_the_schedule_follows_the_shares() -> None:
    cycle = schedule(parse_shares("nmea=970,nmea_file=15,csv=10,parquet=5"))
    assert Counter(cycle) == {"nmea": 970, "nmea_file": 15, "csv": 10, "parquet": 5}
    assert "csv" in cycle[:150]  # spread out, not left for the end


def test_the_same_seed_and_index_make_the_same_input() -> None:
    for name, target in TARGETS.items():
        a = target.make(RandomDraw(case_rng(3, 17)))
        b = target.make(RandomDraw(case_rng(3, 17)))
        c = target.make(RandomDraw(case_rng(3, 18)))
        assert a.to_json() == b.to_json(), name
        assert a.to_json() != c.to_json(), name


def test_crash_files_round_trip_and_a_failing_replay_exits_non_zero(tmp_path: Path, capsys) -> None:
    case = TARGETS["nmea"].make(RandomDraw(random.Random(5)))
    target, again, _meta = load_case(dump_case("nmea", case, "note"))
    assert target.name == "nmea" and again.to_json() == case.to_json()

    good = tmp_path / "good.json"
    good.write_text(dump_case("nmea", case, "replays clean"))
    assert main(["--replay", str(good)]) == 0
    # a damaged gzip is refused with a SourceError: a file that says it must be read fails its replay
    buf = io.BytesIO(gzip.compress(b"MMSI,BaseDateTime,LAT,LON\n211000001,2023-01-01T00:00:00,38,15\n" * 50))
    data = bytearray(buf.getvalue())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.json"
    bad.write_text(dump_case("csv", ExportCase(".csv.gz", bytes(data)), "refused", must_read=True))
    capsys.readouterr()
    assert main(["--replay", str(bad)]) == 1
    assert "the input was refused, not read" in capsys.readouterr().out
    assert json.loads(bad.read_text())["must_read"] is True
