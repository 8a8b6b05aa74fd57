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

import hashlib
import http.client
import json
import logging
import os
import signal
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pandas as pd
import pytest

from service.api.app import create_app
from service.reports import REPORT_FILES
from service.settings import load_settings, redact_url
from tests.api_helpers import (
    Served,
    TestClient,
    assert_api_error,
    fill_store,
    free_port,
    simulated_minutes,
    wait_healthy,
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


# --------------------------------------------------------------------------- report files

SECRET = "TOP-SECRET-outside-the-reports-folder-3c1f"
CONTENT_TYPES = {".html": "text/html", ".json": "application/json", ".csv": "text/csv", ".png": "image/png",
                 ".svg": "image/svg+xml"}


@pytest.fixture(scope="module")
def report_tree(tmp_path_factory):
    """reports/<area>/{2026-03, 2026} with every file, links leading out, and a secret beside the folder."""
    root = tmp_path_factory.mktemp("served")
    outside = root / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_text(SECRET, encoding="utf-8")
    (outside / "report.html").write_text(SECRET, encoding="utf-8")
    reports = root / "reports"
    written = {}
    for period in ("2026-03", "2026"):
        folder = reports / AREA / period
        folder.mkdir(parents=True)
        for name in REPORT_FILES:
            data = f"{period}/{name}: {hashlib.sha256(name.encode()).hexdigest()}".encode()
            (folder / name).write_bytes(data)
            written[(period, name)] = data
    (reports / AREA / "2026-04").mkdir()
    (reports / AREA / "2026-04" / "report.html").symlink_to(outside / "report.html")  # a file link out
    (reports / AREA / "2026-05").symlink_to(outside, target_is_directory=True)  # a folder link out
    (reports / AREA / "notes").mkdir()  # not a period
    (reports / AREA / "notes" / "report.html").write_text(SECRET, encoding="utf-8")
    (reports / AREA / "2026-03" / "extra.txt").write_text(SECRET, encoding="utf-8")  # not a report file
    url = f"sqlite:///{root / 'deci.sqlite'}"
    fill_store(url, simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 1, tzinfo=UTC)),
               {AREA: TZ}).dispose()
    app = create_app(_settings(url, reports_dir=str(reports)))
    return app, written, outside


def test_report_folders_are_listed_and_served_with_their_content_types(report_tree):
    app, written, _ = report_tree
    with TestClient(app, client=("127.0.0.1", 1)) as c:
        listing = c.get(f"/api/v1/areas/{AREA}/reports").json()
        assert [f["period"] for f in listing["items"]] == ["2026", "2026-03"]  # links out and "notes" left out
        assert all(f["files"] == list(REPORT_FILES) for f in listing["items"])
        assert listing["items"][1]["html"] == f"/api/v1/areas/{AREA}/reports/2026-03/report.html"
        for (period, name), data in written.items():
            resp = c.get(f"/api/v1/areas/{AREA}/reports/{period}/{name}")
            assert resp.status_code == 200, (period, name)
            assert resp.content == data
            assert resp.headers["content-type"].split(";")[0] == CONTENT_TYPES[Path(name).suffix]
            assert resp.headers["x-content-type-options"] == "nosniff"
        for missing in ("2026-02/report.html", "2026-03/report.pdf", "2026-03/extra.txt", "notes/report.html",
                        "2026-13/report.html", "26-03/report.html"):
            assert_api_error(c.get(f"/api/v1/areas/{AREA}/reports/{missing}"), 404, "not_found")
        assert_api_error(c.get("/api/v1/areas/atlantis/reports"), 404, "not_found")
        assert c.get("/api/v1/areas/solent/reports").status_code == 404  # not configured in this app


def _raw_get(port: int, target: str) -> tuple[int, bytes]:
    """GET with the request target sent byte for byte (no client-side normalisation of ``..``)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10.0)
    try:
        conn.putrequest("GET", target, skip_accept_encoding=True)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


def test_no_path_traversal_reaches_a_file_outside(report_tree):
    app, _, outside = report_tree
    base = f"/api/v1/areas/{AREA}/reports"
    secret_abs = str(outside / "secret.txt")
    targets = [
        f"{base}/../../../../../../etc/passwd",
        f"{base}/2026-03/../../../../outside/secret.txt",
        f"{base}/2026-03/..%2f..%2f..%2f..%2foutside%2fsecret.txt",
        f"{base}/%2e%2e/%2e%2e/%2e%2e/outside/secret.txt",
        f"{base}/2026-03/%2e%2e%2f%2e%2e%2f%2e%2e%2foutside%2fsecret.txt",
        f"{base}/2026-03/%252e%252e%252fsecret.txt",
        f"{base}/2026-03/%2F{secret_abs.lstrip('/').replace('/', '%2F')}",
        f"{base}/2026-03/{secret_abs}",
        f"{base}/2026-03//etc/passwd",
        f"{base}/2026-03/report.html%00.png",
        f"{base}/2026-03/report.html%00",
        f"{base}/2026-03/..%5c..%5c..%5coutside%5csecret.txt",
        f"{base}/2026-03/..\\..\\..\\outside\\secret.txt",
        f"{base}/2026-04/report.html",  # a link to a file outside
        f"{base}/2026-05/report.html",  # inside a folder link to outside
        f"{base}/2026-05/secret.txt",
        f"{base}/notes/report.html",
        "/api/v1/areas/..%2f..%2foutside/reports/2026-03/report.html",
        "/api/v1/areas/%2e%2e/reports/2026-03/report.html",
    ]
    with Served(app) as server:
        ok_status, ok_body = _raw_get(server.port, f"{base}/2026-03/report.json")
        assert ok_status == 200 and ok_body.startswith(b"2026-03/report.json")
        for target in targets:
            status, body = _raw_get(server.port, target)
            assert status in (400, 404, 422), (target, status)
            assert SECRET.encode() not in body and b"root:" not in body, target
            if status in (404, 422) and body.startswith(b"{"):
                assert set(json.loads(body)) == {"status", "code", "message", "details"}, target


# --------------------------------------------------------------------------- secrets never logged


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _pg_url(user: str = "deci", driver: str = "+psycopg") -> str:
    """A PostgreSQL URL with a password, on a loopback port nobody listens on (connections fail)."""
    return f"postgresql{driver}://{user}:{PASSWORD}@127.0.0.1:{free_port()}/deci"


def _no_secret(text: str, *secrets: str) -> None:
    for secret in secrets:
        assert secret not in text, f"{secret!r} leaked:\n" + "\n".join(
            line for line in text.splitlines() if secret in line)


CLIENT_LOGGERS = ("httpx", "httpcore", "websockets.client")
"""The test's own HTTP and WebSocket clients, which log the URLs they are asked for."""


def _exercise(base: str, ws_base: str) -> None:
    """Requests carrying the token (and a wrong one) every way the API takes it."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with httpx.Client(base_url=base, timeout=10.0) as c:
        assert c.get("/api/v1/areas", params={"access_token": TOKEN}).status_code == 200
        assert c.get("/api/v1/areas", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        assert c.get("/api/v1/areas", params={"access_token": WRONG_TOKEN}).status_code == 401
        assert c.get("/api/v1/areas", headers={"Authorization": f"Bearer {WRONG_TOKEN}"}).status_code == 401
        assert c.get("/api/v1/areas/atlantis/live", params={"access_token": TOKEN}).status_code == 404
        with c.stream("GET", f"/api/v1/areas/{AREA}/stream", params={"access_token": TOKEN}) as resp:
            assert resp.status_code == 200 and next(resp.iter_lines()).startswith("retry:")
    with connect(f"{ws_base}/api/v1/areas/{AREA}/ws?access_token={TOKEN}", open_timeout=10.0) as sock:
        assert json.loads(sock.recv(timeout=10.0))["area"] == AREA
    with pytest.raises(InvalidStatus):
        with connect(f"{ws_base}/api/v1/areas/{AREA}/ws?after=2026-03-01T00:00:00Z&access_token={WRONG_TOKEN}",
                     open_timeout=10.0):
            pass


@pytest.fixture(scope="module")
def keyed_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("secrets")
    url = f"sqlite:///{root / 'deci.sqlite'}"
    fill_store(url, simulated_minutes(AREA, datetime(2026, 3, 1, tzinfo=UTC), datetime(2026, 3, 1, 1, tzinfo=UTC)),
               {AREA: TZ}).dispose()
    return root, url


def test_no_token_in_the_log_of_real_uvicorn_with_its_access_log(keyed_store, caplog):
    _, url = keyed_store
    app = create_app(_settings(url, api_keys=[_digest(TOKEN)]))
    with caplog.at_level(logging.DEBUG):
        with Served(app, access_log=True, log_config=None, log_level="debug") as server:
            _exercise(server.base, f"ws://127.0.0.1:{server.port}")
    server_side = [r for r in caplog.records if not r.name.startswith(CLIENT_LOGGERS)]
    assert {r.name for r in server_side} >= {"uvicorn.access", "uvicorn.error"}
    _no_secret("\n".join(f"{r.name} {r.getMessage()}" for r in server_side), TOKEN, WRONG_TOKEN)
    access = [r.getMessage() for r in caplog.records if r.name == "uvicorn.access"]
    assert len(access) >= 5 and any("/api/v1/areas?access_token=*** " in m for m in access), access
    assert any("WebSocket" in r.getMessage() and "access_token=***" in r.getMessage() for r in caplog.records)


def test_no_password_in_the_log_or_answers_of_an_app_whose_database_is_down(caplog):
    settings = _settings(_pg_url(), api_keys=[_digest(TOKEN)])
    from service.settings import settings_as_json

    _no_secret(settings_as_json(settings), PASSWORD, TOKEN)
    _no_secret(redact_url(settings.store.database_url), PASSWORD)
    with caplog.at_level(logging.DEBUG):
        with TestClient(create_app(settings), client=("127.0.0.1", 1), raise_server_exceptions=False) as c:
            auth = {"Authorization": f"Bearer {TOKEN}"}
            bodies = [c.get(path, headers=auth) for path in
                      ("/readyz", "/api/v1/areas", f"/api/v1/areas/{AREA}/live", f"/api/v1/areas/{AREA}/monthly")]
    assert [r.status_code for r in bodies] == [503, 500, 500, 500]
    assert "connection" in bodies[0].json()["message"].lower()  # the driver's reason, without credentials
    _no_secret(caplog.text + "".join(r.text for r in bodies), PASSWORD, TOKEN)
    assert any(r.levelno >= logging.ERROR for r in caplog.records)  # the failures were logged


def _config(root: Path, url: str) -> Path:
    path = root / f"deci-{free_port()}.toml"
    path.write_text(
        f'[store]\ndata_dir = "{root}"\ndatabase_url = "{url}"\n[api]\nstream_poll_s = 0.2\n'
        f'[[areas]]\nname = "{AREA}"\nbbox = [15.45, 37.90, 15.80, 38.35]\ntimezone = "{TZ}"\n',
        encoding="utf-8",
    )
    return path


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DECI_")}
    return {**env, "PYTHONUNBUFFERED": "1", **extra}


def _serve(root: Path, url: str, env: dict[str, str], exercise) -> str:
    """``deci serve`` in a subprocess: wait for /healthz, run ``exercise(base, port)``, stop; all its output.

    The output goes to a file, not a pipe: a pipe nobody reads fills up and stalls the server.
    """
    port = free_port()
    log_path = root / f"serve-{port}.log"
    with open(log_path, "w", encoding="utf-8") as log:
        proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--config", str(_config(root, url)),
                                 "--port", str(port)], cwd=root, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, proc, timeout_s=START_TIMEOUT_S, output=lambda: log_path.read_text(encoding="utf-8"))
        exercise(base, port)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    return log_path.read_text(encoding="utf-8")


def _exercise_database_down(base: str, port: int) -> None:
    """The token every way the API takes it, against a server whose database cannot be reached."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with httpx.Client(base_url=base, timeout=10.0) as c:
        ready = c.get("/readyz", params={"access_token": TOKEN})
        assert_api_error(ready, 503, "not_ready")
        assert_api_error(c.get("/api/v1/areas", headers={"Authorization": f"Bearer {WRONG_TOKEN}"}), 401)
        assert_api_error(c.get("/api/v1/config", params={"access_token": WRONG_TOKEN}), 401)
        assert c.get("/api/v1/config", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        with c.stream("GET", f"/api/v1/areas/{AREA}/stream", params={"access_token": TOKEN}) as resp:
            assert resp.status_code == 200 and next(resp.iter_lines()).startswith("retry:")
    # the server ends a connection after an unhandled error: this one has its own
    failed = httpx.get(f"{base}/api/v1/areas", params={"access_token": TOKEN}, timeout=10.0)
    assert_api_error(failed, 500, "internal_error")
    with connect(f"ws://127.0.0.1:{port}/api/v1/areas/{AREA}/ws?access_token={TOKEN}", open_timeout=10.0):
        pass
    with pytest.raises(InvalidStatus):
        with connect(f"ws://127.0.0.1:{port}/api/v1/areas/{AREA}/ws?access_token={WRONG_TOKEN}", open_timeout=10.0):
            pass


def test_deci_serve_and_ingest_print_no_secret(tmp_path):
    """An API key, a database password and ?access_token= : none in any line ``deci serve``/``deci ingest`` print."""
    env = _env(DECI_API__API_KEYS=_digest(TOKEN))
    out = _serve(tmp_path, _pg_url(), env, _exercise_database_down)
    _no_secret(out, PASSWORD, TOKEN, WRONG_TOKEN)
    assert "deci:***@127.0.0.1" in out  # the start-up line names the database, password hidden
    assert "WebSocket" in out and "access_token=***" in out  # uvicorn printed the query string, redacted
    assert "Traceback" in out  # the failed /areas was logged in full: still no password
    done = subprocess.run([sys.executable, "-m", "service", "ingest", "--config", str(_config(tmp_path, _pg_url())),
                           "--source", "sim", "--speed", "0"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2, done.stderr[-2000:]
    _no_secret(done.stdout + done.stderr, PASSWORD, TOKEN)
    assert "deci:***@127.0.0.1" in done.stderr, done.stderr[-2000:]
