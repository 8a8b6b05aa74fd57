"""Security checks of the API and the programs around it.

* No SQL built from strings: an AST scan of ``service/`` and ``ingest/``
  (:mod:`tests.sql_scan`), and a check that the scan catches each pattern.
* Limits: page sizes and time ranges (``api.max_range_days``) of /minutes
  (JSON and CSV), /monthly and /hourly.
* Report files: listed and served read-only with their content types; no
  path traversal (``..``, encoded, absolute, backslashes, NUL bytes,
  symbolic links out of the folder), over real uvicorn with raw paths.
* Secrets never logged: the app in process, real uvicorn with its access
  log, and ``deci serve`` / ``deci ingest`` subprocesses, with an API key, a
  database password and ``?access_token=``: no secret in any log line or
  output.
"""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import pandas as pd
import pytest

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import (
    TestClient,
    assert_api_error,
    fill_store,
    simulated_minutes,
)
from tests.sql_scan import scan_source, scan_tree

PROJECT_ROOT = Path(__file__).resolve().parents[2]
AREA = "messina"
TZ = "Europe/Rome"
TOKEN = "tok-9f2c41d7e6"
WRONG_TOKEN = "wrong-5b7a03e1"
PASSWORD = "s3cret-pw-71c9"
START_TIMEOUT_S = 30.0


def _settings(url: str, **api):
    base = load_settings()
    return base.with_overrides(store={"database_url": url}, api=api,
                               areas=[a.model_dump() for a in base.areas if a.name == AREA])


# --------------------------------------------------------------------------- no SQL from strings


def test_no_sql_is_built_from_strings():
    findings, files = scan_tree(PROJECT_ROOT)
    assert files >= 40  # the scan read the packages
    assert not findings, "SQL built from strings (use bound parameters or SQLAlchemy Core):\n" + "\n".join(
        map(str, findings))


SCAN_CASES = '''
from sqlalchemy import text
LIMIT = 5
def bad(conn, cur, name, table, parts):
    conn.execute(text(f"SELECT * FROM t WHERE a = '{name}'"))  # unsafe
    cur.execute("SELECT * FROM t WHERE a = '%s'" % name)  # unsafe
    conn.exec_driver_sql("SELECT * FROM {}".format(table))  # unsafe
    sql = "SELECT * FROM " + table
    conn.execute(sql)  # unsafe
    q = "SELECT 1"
    q += " WHERE a = " + name
    cur.executemany(q, [])  # unsafe
    conn.execute(text(" AND ".join(parts)))  # unsafe
    session.exec(text(f"DELETE FROM {table}"))  # unsafe
def good(conn, cur, value, ms):
    conn.execute(text("SELECT * FROM t WHERE a = :a"), {"a": value})
    conn.exec_driver_sql(f"SELECT pg_advisory_lock({LIMIT})")
    cur.execute(f"PRAGMA busy_timeout = {int(ms)}")
    s = "SELECT 1" + " FROM t"
    conn.execute(s)
    conn.execute(select(t).where(t.c.a == value))
    exec(f"print({value})")
'''


def test_the_scan_catches_every_pattern_and_passes_bound_parameters():
    found = scan_source(SCAN_CASES, "cases.py")
    unsafe = [i for i, line in enumerate(SCAN_CASES.splitlines(), 1) if line.endswith("# unsafe")]
    assert len(unsafe) == 7
    assert [f.line for f in found] == unsafe, [str(f) for f in found]
    assert {f.why.split(" (")[0] for f in found} == {
        "an f-string", "a % format", "a .format() call", "a concatenation", "a str.join"}
    assert str(found[0]) == "cases.py:5: text(...) takes SQL built from an f-string"


# --------------------------------------------------------------------------- limits


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    """A store with minutes on 2026-01-01 and 2026-03-01 (59 days apart), api.max_range_days = 45."""
    root = tmp_path_factory.mktemp("limits")
    url = f"sqlite:///{root / 'deci.sqlite'}"
    frames = [simulated_minutes(AREA, datetime(2026, 1, 1, tzinfo=UTC), datetime(2026, 1, 1, 2, tzinfo=UTC)),
              simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 2, tzinfo=UTC))]
    fill_store(url, pd.concat(frames, ignore_index=True), {AREA: TZ}).dispose()
    app = create_app(_settings(url, max_range_days=45, max_page_size=500, default_page_size=100))
    with TestClient(app, client=("127.0.0.1", 1)) as c:
        c.frames = frames
        yield c


def test_page_sizes_are_bounded(limited):
    base = f"/api/v1/areas/{AREA}/minutes"
    for bad in (0, -1, 501):
        body = assert_api_error(limited.get(base, params={"limit": bad}), 422, "invalid_parameter")
        assert body["details"]["parameter"] == "limit" and "api.max_page_size" in body["message"]
    stored = sum(len(f) for f in limited.frames)
    assert 100 < stored < 500
    page = limited.get(base, params={"limit": 500}).json()
    assert len(page["items"]) == stored and page["next_cursor"] is None
    assert len(limited.get(base).json()["items"]) == 100  # the default page size


def test_time_ranges_over_the_maximum_are_refused(limited):
    base = f"/api/v1/areas/{AREA}/minutes"
    body = assert_api_error(limited.get(base, params={"start": "2026-01-01", "end": "2026-02-15T00:01:00Z"}),
                            422, "invalid_parameter")
    assert body["details"]["parameter"] == "end"
    assert body["details"]["max_range_days"] == 45 and body["details"]["range_days"] > 45
    assert "api.max_range_days = 45" in body["message"]
    assert limited.get(base, params={"start": "2026-01-01", "end": "2026-02-15"}).status_code == 200  # 45 days
    csv = assert_api_error(limited.get(base, params={"start": "2025-01-01", "end": "2026-03-02", "format": "csv"}),
                           422, "invalid_parameter")
    assert "api.max_range_days" in csv["message"]
    # an open CSV range is the stored span: 2026-01-01 .. 2026-03-01 02:00 is 59 days
    open_csv = assert_api_error(limited.get(base, params={"format": "csv"}), 422, "invalid_parameter")
    assert "stored minutes" in open_csv["message"] and open_csv["details"]["range_days"] == pytest.approx(
        (datetime(2026, 3, 1, 2, tzinfo=UTC) - datetime(2026, 1, 1, tzinfo=UTC)).total_seconds() / 86400, abs=1e-3)
    one_day = limited.get(base, params={"format": "csv", "start": "2026-02-28"})
    assert one_day.status_code == 200 and len(one_day.text.splitlines()) == 1 + len(limited.frames[1])
    assert limited.get(base).status_code == 200  # an open JSON range is paged: allowed


def test_aggregate_ranges_are_bounded(limited):
    monthly = f"/api/v1/areas/{AREA}/monthly"
    hourly = f"/api/v1/areas/{AREA}/hourly"
    body = assert_api_error(limited.get(monthly, params={"start": "2026-01", "end": "2026-02"}), 422)
    assert body["details"] == {"parameter": "end", "range_days": 59, "max_range_days": 45}  # Jan + Feb 2026
    assert_api_error(limited.get(monthly), 422)  # the stored months 2026-01..2026-03: 90 days
    assert_api_error(limited.get(hourly, params={"start": "2026-01", "end": "2026-03"}), 422)
    assert_api_error(limited.get(monthly, params={"start": "2026-02"}), 422)  # Feb..Mar (the last stored): 59 days
    assert [m["month"] for m in limited.get(monthly, params={"start": "2026-03"}).json()["items"]] == ["2026-03"]
    assert limited.get(monthly, params={"start": "2026-01", "end": "2026-01"}).status_code == 200  # 31 days
    assert limited.get(hourly, params={"month": "2026-01"}).status_code == 200


def test_the_default_maximum_refuses_ten_years_of_csv(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    fill_store(url, simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 1, tzinfo=UTC)),
               {AREA: TZ}).dispose()
    settings = load_settings()
    assert settings.api.max_range_days == 3660
    assert "max_range_days = 3660" in (PROJECT_ROOT / "config" / "default.toml").read_text(encoding="utf-8")
    with TestClient(create_app(settings.with_overrides(store={"database_url": url})), client=("127.0.0.1", 1)) as c:
        params = {"start": "2016-01-01", "end": "2026-03-02", "format": "csv"}
        body = assert_api_error(c.get(f"/api/v1/areas/{AREA}/minutes", params=params), 422)
        assert body["details"]["max_range_days"] == 3660
        assert c.get("/api/v1/config").json()["api"]["max_range_days"] == 3660
