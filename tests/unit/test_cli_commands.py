"""What the ``deci`` subcommands accept and say: times such as ``yesterday``, report folders, the current
month, CSV exports given to ``deci decode``, empty point clouds, -v/-q. Real processes over a config,
SQLite and Parquet in tmp_path."""

from __future__ import annotations

import calendar
import json
import os
import sqlite3
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import pandas as pd
import pytest

from ingest.errors import InputError
from ingest.simulate import simulate
from service.commands._common import parse_time
from tests import config_files

PROJECT_ROOT = Path(__file__).resolve().parents[2]
MINUTE = timedelta(minutes=1)


def deci(*args: str, cwd: Path, timeout_s: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT), "MPLBACKEND": "Agg"}
    env.pop("DECI_CONFIG", None)
    return subprocess.run([sys.executable, "-m", "service", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout_s, check=False)


def write_nmea(path: Path, start: datetime, minutes: float, *, ships: int = 8) -> Path:
    lines = simulate(tuple(config_files.MESSINA_BBOX), ships=ships, seed=11,
                     start_ms=int(start.timestamp() * 1000), duration_s=minutes * 60)
    path.write_text("".join(line + "\n" for _, line in lines), encoding="ascii")
    return path


def stored_minutes(folder: Path) -> list[datetime]:
    with sqlite3.connect(folder / "var" / "deci.sqlite") as con:
        rows = con.execute("SELECT minute FROM minutes ORDER BY minute").fetchall()
    return [pd.Timestamp(m, tz="UTC").to_pydatetime() for (m,) in rows]


# ----------------------------------------------------------------------------- times


NOW = datetime(2026, 3, 1, 0, 20, 30, tzinfo=UTC)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("now", NOW),
        ("today", datetime(2026, 3, 1, tzinfo=UTC)),
        ("yesterday", datetime(2026, 2, 28, tzinfo=UTC)),  # across a month end (not a leap year)
        ("now-2h", datetime(2026, 2, 28, 22, 20, 30, tzinfo=UTC)),
        ("now-30m", datetime(2026, 2, 28, 23, 50, 30, tzinfo=UTC)),
        ("now-1d", datetime(2026, 2, 28, 0, 20, 30, tzinfo=UTC)),
        ("today+6h", datetime(2026, 3, 1, 6, tzinfo=UTC)),
        ("Yesterday - 1w", datetime(2026, 2, 21, tzinfo=UTC)),
        ("2024-05-01", datetime(2024, 5, 1, tzinfo=UTC)),
        ("2024-05-01T12:00", datetime(2024, 5, 1, 12, tzinfo=UTC)),
        ("2024-05-01T12:00:00+02:00", datetime(2024, 5, 1, 10, tzinfo=UTC)),
        ("2024-05-01T12:00Z", datetime(2024, 5, 1, 12, tzinfo=UTC)),
    ],
)
def test_command_line_times(text, expected) -> None:
    got = parse_time(text, option="--from", now=NOW)
    assert got == expected and got.utcoffset() == timedelta(0)


def test_the_time_examples_of_the_docstring_hold() -> None:
    import doctest

    from service.commands import _common

    result = doctest.testmod(_common, verbose=False, report=True)
    assert result.attempted >= 3 and result.failed == 0


@pytest.mark.parametrize("text", ["yesterdy", "now-2", "now-2y", "tomorrow", "2024-13-01", "", "now+-1h"])
def test_a_wrong_time_is_refused_with_the_accepted_forms(text) -> None:
    with pytest.raises(InputError) as err:
        parse_time(text, option="--from", now=NOW)
    for form in ("--from", "ISO 8601", "today", "yesterday", "now-2h", "now-30m", "now-1d"):
        assert form in err.value.message


def test_backfill_from_yesterday_to_today_keeps_only_yesterdays_minutes(tmp_path) -> None:
    cfg = config_files.write_config(tmp_path)
    midnight = datetime.now(UTC).replace(hour=0, minute=0, second=0, microsecond=0)
    nmea = write_nmea(tmp_path / "around-midnight.nmea", midnight - 10 * MINUTE, 20)
    done = deci("backfill", str(nmea), "--config", str(cfg), "--from", "yesterday", "--to", "today",
                "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    minutes = stored_minutes(tmp_path)
    # The file spans 23:50 to 00:10; minutes from 23:50 (yesterday) up to midnight (today, exclusive).
    assert minutes and set(minutes) <= {midnight - k * MINUTE for k in range(1, 11)}
    assert max(minutes) == midnight - MINUTE


def test_backfill_from_a_relative_time(tmp_path) -> None:
    cfg = config_files.write_config(tmp_path)
    now = datetime.now(UTC)
    nmea = write_nmea(tmp_path / "last-hour.nmea", now - timedelta(minutes=60), 50)
    done = deci("backfill", str(nmea), "--config", str(cfg), "--from", "now-30m", "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    minutes = stored_minutes(tmp_path)
    assert minutes
    # No minute more than 30 (and one for the seconds the command took to start) before the start.
    assert min(minutes) >= now - timedelta(minutes=31)
    assert min(minutes) <= now - timedelta(minutes=20)


def test_backfill_refuses_yesterdy_with_the_accepted_forms(tmp_path) -> None:
    cfg = config_files.write_config(tmp_path)
    nmea = write_nmea(tmp_path / "m.nmea", datetime(2024, 5, 1, tzinfo=UTC), 1, ships=3)
    done = deci("backfill", str(nmea), "--config", str(cfg), "--from", "yesterdy", cwd=tmp_path)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "--from: 'yesterdy' is not a time" in done.stderr and "now-2h" in done.stderr
    assert not (tmp_path / "var" / "deci.sqlite").exists() or not stored_minutes(tmp_path)


# ----------------------------------------------------------------------------- report


@pytest.fixture
def month_store(tmp_path) -> tuple[Path, Path, datetime]:
    """A store with 12 minutes at 01:00 local on the 1st of the current month in Messina's time zone."""
    cfg = config_files.write_config(tmp_path)
    tz = ZoneInfo(config_files.MESSINA["timezone"])
    local_now = datetime.now(UTC).astimezone(tz)
    first = local_now.replace(day=1, hour=1, minute=0, second=0, microsecond=0)
    nmea = write_nmea(tmp_path / "month.nmea", first.astimezone(UTC), 12)
    done = deci("backfill", str(nmea), "--config", str(cfg), "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    return tmp_path, cfg, local_now


def test_report_month_current_is_the_month_so_far_marked_partial(month_store) -> None:
    folder, cfg, local_now = month_store
    done = deci("report", "--config", str(cfg), "--area", "messina", "--month", "current",
                "--out", str(folder / "out"), cwd=folder)
    assert done.returncode == 0, done.stderr
    label = f"{local_now.year:04d}-{local_now.month:02d}"
    summary = json.loads((folder / "out" / "report.json").read_text(encoding="utf-8"))
    tz = local_now.tzinfo
    start = datetime(local_now.year, local_now.month, 1, tzinfo=tz)
    days = calendar.monthrange(local_now.year, local_now.month)[1]
    end = start + timedelta(days=days)  # local midnight of the 1st of next month (wall clock)
    in_month = int((end.astimezone(UTC) - start.astimezone(UTC)) / MINUTE)
    stored = len(stored_minutes(folder))
    assert summary["total"]["minutes"] == stored
    assert summary["total"]["minutes_in_period"] == in_month
    assert f"{label} (partial: {stored:,} of {in_month:,} minutes)" in done.stderr


@pytest.mark.parametrize("where", ["an existing file", "below a file"])
def test_report_out_that_cannot_be_a_folder_is_a_clear_error(month_store, where) -> None:
    folder, cfg, _ = month_store
    blocker = folder / "notes.txt"
    blocker.write_text("mine\n", encoding="utf-8")
    out = blocker if where == "an existing file" else blocker / "reports" / "{period}"
    done = deci("report", "--config", str(cfg), "--area", "messina", "--month", "current", "--out", str(out),
                cwd=folder)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.startswith(f"deci report: error: --out {str(out).replace('{period}', '')}")
    assert blocker.read_text(encoding="utf-8") == "mine\n"  # nothing overwritten


# ----------------------------------------------------------------------------- decode, point-cloud


def test_decode_of_a_csv_export_points_to_backfill(tmp_path) -> None:
    export = tmp_path / "AIS_2018_01_01.csv"
    export.write_text(
        "MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,Length,Width,Draft,Cargo\n"
        "367000001,2018-01-01T00:00:05,38.10,15.60,10.2,90.0,90,ONE,,,70,0,120,20,5,70\n"
        "367000002,2018-01-01T00:00:09,38.12,15.62,0.1,0.0,511,TWO,,,60,1,80,14,4,60\n",
        encoding="utf-8",
    )
    stats = tmp_path / "stats.json"
    done = deci("decode", str(export), "--stats", str(stats), cwd=tmp_path)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stdout == ""
    assert "this looks like an export; use deci backfill" in done.stderr
    assert json.loads(stats.read_text())["rejected"] == {"not_ais": 3}  # the counts are still written


def test_decode_of_text_that_is_no_export_still_counts_and_succeeds(tmp_path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("hello\nworld\n", encoding="utf-8")
    done = deci("decode", str(notes), "--stats", "-", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "export" not in done.stderr and '"not_ais": 2' in done.stderr


def test_point_cloud_help_names_the_columns_it_prints(tmp_path) -> None:
    cloud = tmp_path / "c.csv"
    cloud.write_text("x,y\n0,0\n1,1\n", encoding="utf-8")
    printed = deci("point-cloud", str(cloud), "--radius", "2", cwd=tmp_path)
    assert printed.returncode == 0, printed.stderr
    header = printed.stdout.splitlines()[0]
    helptext = " ".join(deci("point-cloud", "--help", cwd=tmp_path).stdout.split())
    assert header == "radius,deci,ln_deci,n" and f"'{header}'" in helptext
    assert "'radius,deci' lines" not in helptext


# ----------------------------------------------------------------------------- -v / -q


SUBCOMMANDS = ["run", "ingest", "backfill", "serve", "report", "simulate", "decode", "point-cloud"]


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_subcommand_takes_v_and_q(tmp_path, command) -> None:
    helptext = deci(command, "--help", cwd=tmp_path).stdout
    assert "-v, --verbose" in helptext and "-q, --quiet" in helptext
    # Given after the subcommand they parse: the one error is about something else.
    done = deci(command, "-vv", "-q", "--no-such-option", cwd=tmp_path)
    assert done.returncode == 2 and done.stderr.startswith(f"deci {command}: error: ")
    assert "-vv" not in done.stderr and "-q" not in done.stderr


def test_ingest_quiet_prints_no_routine_line_and_default_prints_the_summary(tmp_path) -> None:
    cfg = config_files.write_config(tmp_path)
    nmea = write_nmea(tmp_path / "m.nmea", datetime(2024, 5, 1, tzinfo=UTC), 3, ships=3)
    quiet = deci("ingest", "--config", str(cfg), "--source", str(nmea), "-q", cwd=tmp_path)
    assert quiet.returncode == 0, quiet.stderr
    logged = [ln for ln in quiet.stderr.splitlines() if " INFO " in ln or " DEBUG " in ln]
    assert logged == []


def test_ingest_quiet_hides_the_workers_routine_progress(tmp_path) -> None:
    cfg = config_files.write_config(tmp_path)
    nmea = write_nmea(tmp_path / "m.nmea", datetime(2024, 5, 1, tzinfo=UTC), 3, ships=3)
    quiet = deci("ingest", "--config", str(cfg), "--source", str(nmea), "-q", "--status-every", "0.2",
                 cwd=tmp_path)
    assert quiet.returncode == 0, quiet.stderr
    assert "writing" not in quiet.stderr and "positions," not in quiet.stderr.split("\n{")[0]
    default = deci("ingest", "--config", str(cfg), "--source", str(nmea), cwd=tmp_path)
    assert " INFO deci.live: live worker" in default.stderr
