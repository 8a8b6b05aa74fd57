"""The dashboard in a real browser against a real server whose store is being fed.

Debian's chromium (``/usr/bin/chromium``, never a downloaded browser) driven by
Playwright loads ``/`` from ``deci serve`` on a free loopback port. While the
test runs, ``deci ingest`` replays simulated AIS (``deci simulate``) at 30x,
closing a minute every two seconds into the same store. The test checks that
the ships of the minute shown are drawn (one SVG circle per stored ship, one
ring per ship with a radius), that the live value follows a new minute, that
the console stays clean (also for an area with no data) and saves screenshots
at laptop and wall-display sizes into tmp_path.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from service.settings import load_settings
from service.store import open_store

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
AREA = "messina"
BBOX = (15.45, 37.90, 15.80, 38.35)
PROJECT_ROOT = Path(__file__).resolve().parents[2]
TOKEN = "dashboard-test-token"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def minutes_frame(rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows)
    frame["minute"] = pd.to_datetime(frame["minute"], utc=True)
    return frame


@pytest.fixture(scope="module")
def chromium_path() -> Path:
    if not CHROMIUM.exists():
        pytest.skip(f"Debian's chromium is not installed at {CHROMIUM} (`make browser` or apt-get install chromium)")
    return CHROMIUM


def wait_for(check, timeout_s: float, what: str):
    """Poll ``check()`` until it returns a truthy value (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@contextlib.contextmanager
def running_stack(tmp_path: Path, token: str | None = None):
    """`deci serve` over a store fed live by `deci ingest` replaying simulated AIS (a minute every 2 s).

    Three months of sparse older minutes are written first through ``Store.write``,
    so that the hour-of-day heat map and the monthly table have history. With a
    ``token`` the API requires that key.
    """
    keys = f'api_keys = ["{hashlib.sha256(token.encode()).hexdigest()}"]' if token else ""
    var = tmp_path / "var"
    cfg = tmp_path / "deci.toml"
    cfg.write_text(
        f"""
[store]
data_dir = "{var}"
database_url = "sqlite:///{var / 'deci.sqlite'}"

[api]
stream_poll_s = 0.2
{keys}

[simulate]
ships = 25

[[areas]]
name = "{AREA}"
bbox = [{", ".join(map(str, BBOX))}]
timezone = "Europe/Rome"

[[areas]]
name = "quiet"
bbox = [10.0, 40.0, 10.5, 40.4]
""",
        encoding="utf-8",
    )
    settings = load_settings(cfg)
    rng = np.random.default_rng(5)
    now = pd.Timestamp(datetime.now(UTC)).floor("min")
    replay_start = now - pd.Timedelta(minutes=30)
    history = pd.date_range(now - pd.Timedelta(days=92), replay_start - pd.Timedelta(hours=1), freq="37min")
    hist_deci = rng.lognormal(0.8 + 0.5 * np.sin(history.hour.to_numpy() / 24 * 2 * np.pi), 0.2)
    rows = [
        {"area": AREA, "minute": t, "deci": d, "ln_deci": float(np.log(d)), "n_ships": 12, "n_moving": 8,
         "coord_mode": "degrees"}
        for t, d in zip(history, hist_deci, strict=True)
    ]
    with open_store(settings) as store:
        store.write(minutes_frame(rows))

    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    nmea = tmp_path / "sim.nmea"
    sim = subprocess.run(
        [sys.executable, "-m", "service", "simulate", "--config", str(cfg), "--area", AREA, "--seed", "3",
         "--start", replay_start.isoformat(), "--minutes", "60", "--speed", "0", "--out", str(nmea), "--quiet"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert sim.returncode == 0, sim.stderr

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    logs = [(tmp_path / "server.log").open("w"), (tmp_path / "worker.log").open("w")]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "service", "serve", "--config", str(cfg), "--host", "127.0.0.1", "--port", str(port)],
            cwd=tmp_path, env=env, stdout=logs[0], stderr=subprocess.STDOUT,
        ),
        subprocess.Popen(
            [sys.executable, "-m", "service", "ingest", "--config", str(cfg), "--area", AREA,
             "--source", f"replay:{nmea}?speed=30"],
            cwd=tmp_path, env=env, stdout=logs[1], stderr=subprocess.STDOUT,
        ),
    ]

    def healthy() -> bool:
        try:
            with urllib.request.urlopen(base + "/healthz", timeout=1) as r:
                return r.status == 200
        except OSError:
            return False

    def replayed_minutes() -> int:
        with open_store(settings, create=False) as store:
            return int((store.read_minutes(AREA, start=replay_start.to_pydatetime()))["minute"].size)

    try:
        for p, name in zip(procs, ("deci serve", "deci ingest"), strict=True):
            if p.poll() is not None:
                pytest.fail(f"{name} exited early: {p.returncode}")
        wait_for(healthy, 30, "deci serve to answer /healthz")
        wait_for(lambda: replayed_minutes() >= 2, 40, "the live worker's first minutes")
        yield base, settings
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for f in logs:
            f.close()


@pytest.fixture(scope="module")
def served(tmp_path_factory, chromium_path):
    with running_stack(tmp_path_factory.mktemp("stack")) as stack:
        yield stack


@pytest.fixture
def served_with_key(tmp_path, chromium_path):
    with running_stack(tmp_path, token=TOKEN) as stack:
        yield stack


def stored_minute(settings, minute: str) -> tuple[dict, pd.DataFrame]:
    """The stored minute row and its ship rows, read straight from the store."""
    at = pd.Timestamp(minute).to_pydatetime()
    with open_store(settings, create=False) as store:
        rows = store.read_minutes(AREA, start=at, end=at + timedelta(minutes=1))
        ships = store.read_ships(AREA, at)
    assert len(rows) == 1, f"no stored minute {minute}"
    return rows.iloc[0].to_dict(), ships


@pytest.fixture(scope="module")
def browser(chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(chromium_path), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def open_page(browser, url: str, viewport: dict):
    page = browser.new_page(viewport=viewport)
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console.{m.type}: {m.text}") if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"requestfailed: {r.url} {r.failure}")
            if not r.url.endswith("/stream") else None)
    page.goto(url)
    return page, problems


MAP_STATE = """() => {
  const svg = document.getElementById('map');
  return {minute: svg.getAttribute('data-minute'), ships: svg.querySelectorAll('circle.ship').length,
          radii: svg.querySelectorAll('ellipse.radius').length};
}"""


def test_dashboard_draws_ships_and_follows_the_live_feed(served, browser, tmp_path):
    base, settings = served
    page, problems = open_page(browser, base + "/", {"width": 1366, "height": 768})
    page.wait_for_selector("#map[data-minute] circle.ship", timeout=15_000)

    # The ships drawn are exactly the ships stored for the minute the map shows.
    state = page.evaluate(MAP_STATE)
    row, ships = stored_minute(settings, state["minute"])
    assert state["ships"] == len(ships) == row["n_ships"] > 0
    moving = np.isfinite(ships["radius_deg"]) & (ships["radius_deg"] > 0)
    assert state["radii"] == int(moving.sum())

    # The live value follows a new minute from the SSE feed.
    first_minute = page.get_attribute("#live-ln", "data-minute")
    first_text = page.inner_text("#live-ln")
    first_row, _ = stored_minute(settings, first_minute)
    assert first_text == f"{first_row['ln_deci']:.3f}"
    page.wait_for_function(
        "m => document.getElementById('live-ln').getAttribute('data-minute') !== m", arg=first_minute, timeout=15_000
    )
    new_minute = page.get_attribute("#live-ln", "data-minute")
    row, ships = stored_minute(settings, new_minute)
    assert pd.Timestamp(new_minute) > pd.Timestamp(first_minute)
    assert page.inner_text("#live-ln") == f"{row['ln_deci']:.3f}"
    assert page.inner_text("#live-ships") == f"{row['n_ships']} ships"
    assert (page.inner_text("#live-ln") != first_text) == (f"{row['ln_deci']:.3f}" != f"{first_row['ln_deci']:.3f}")
    # ... and the map follows it too.
    page.wait_for_function(
        "m => document.getElementById('map').getAttribute('data-minute') === m", arg=new_minute, timeout=10_000
    )
    assert page.evaluate(MAP_STATE)["ships"] == len(ships)

    # The other panels have data: 24 h series, heat map cells, monthly rows with units.
    assert page.locator("#series path.line-ln").count() == 1
    with urllib.request.urlopen(f"{base}/api/v1/areas/{AREA}/monthly", timeout=10) as r:
        months = json.loads(r.read())["items"]
    assert page.locator("#heat rect.cell").count() > 24
    assert page.locator("#monthly tbody tr").count() == len(months)
    assert "min" in page.inner_text("#monthly tbody tr:first-child td:last-child")
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")

    page.screenshot(path=str(tmp_path / "dashboard-laptop.png"), full_page=True)
    assert problems == []


def test_dashboard_on_a_wall_display_and_with_an_empty_area(served, browser, tmp_path):
    base, _ = served
    page, problems = open_page(browser, base + "/", {"width": 2560, "height": 1440})
    page.wait_for_selector("#map[data-minute] circle.ship", timeout=15_000)
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    box = page.locator("#map").bounding_box()
    assert box is not None and box["width"] > 900       # the map uses the big screen
    page.screenshot(path=str(tmp_path / "dashboard-wall.png"))

    # An area with no minute yet: every panel says so, nothing fails.
    page.select_option("#area", "quiet")
    page.wait_for_function("() => !document.getElementById('series-empty').hidden", timeout=10_000)
    page.wait_for_function("() => document.getElementById('feed').dataset.state === 'open'", timeout=10_000)
    assert page.locator("#map circle.ship").count() == 0
    assert page.inner_text("#live-ln") == "–"
    assert not page.locator("#map-empty").is_hidden()
    assert not page.locator("#heat-empty").is_hidden() and not page.locator("#monthly-empty").is_hidden()
    page.wait_for_timeout(1500)   # a feed tick or two: still nothing to draw, still no errors
    page.screenshot(path=str(tmp_path / "dashboard-empty.png"))
    assert problems == []


def test_dashboard_with_an_api_key_passes_the_token_to_every_request(served_with_key, browser):
    base, settings = served_with_key
    with pytest.raises(urllib.error.HTTPError) as denied:
        urllib.request.urlopen(f"{base}/api/v1/areas", timeout=5)
    assert denied.value.code == 401
    page, problems = open_page(browser, base + "/?access_token=" + TOKEN, {"width": 1280, "height": 800})
    page.wait_for_selector("#map[data-minute] circle.ship", timeout=15_000)
    state = page.evaluate(MAP_STATE)
    _, ships = stored_minute(settings, state["minute"])
    assert state["ships"] == len(ships)
    page.wait_for_function("() => document.getElementById('feed').dataset.state === 'open'", timeout=10_000)
    first = page.get_attribute("#live-ln", "data-minute")
    page.wait_for_function(
        "m => document.getElementById('live-ln').getAttribute('data-minute') !== m", arg=first, timeout=15_000
    )
    assert problems == []


# A server with the proposed GET /api/v1/config (the dashboard's settings) added in front of the
# dashboard mount, so that the tile path of the page is exercised against a loopback tile server.
CONFIG_SERVER = """
import sys
import uvicorn
from service.api.app import create_app
from service.settings import load_settings

settings = load_settings(sys.argv[1])
app = create_app(settings)

@app.get("/api/v1/config")
def config() -> dict:
    return {"dashboard": {"tile_url": settings.dashboard.tile_url}}

app.router.routes.insert(0, app.router.routes.pop())
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[2]), log_level="warning")
"""


def png_tile() -> bytes:
    """A 256 x 256 grey PNG, built by hand (zlib + the PNG chunk layout)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"".join(b"\x00" + b"\x60" * 256 for _ in range(256))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 256, 256, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def test_a_configured_tile_url_adds_a_base_map(served, browser, tmp_path):
    import http.server
    import math
    import re

    _, settings = served
    tile = png_tile()
    requested: list[tuple[int, int, int]] = []

    class Tiles(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802
            m = re.fullmatch(r"/tiles/(\d+)/(\d+)/(\d+)\.png", self.path)
            if not m:
                self.send_error(404)
                return
            requested.append(tuple(map(int, m.groups())))
            self.send_response(200)
            self.send_header("Content-Type", "image/png")
            self.send_header("Content-Length", str(len(tile)))
            self.end_headers()
            self.wfile.write(tile)

        def log_message(self, *args) -> None:
            pass

    tiles = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Tiles)
    tile_thread = threading.Thread(target=tiles.serve_forever, daemon=True)
    tile_thread.start()
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT),
           "DECI_DASHBOARD__TILE_URL": f"http://127.0.0.1:{tiles.server_address[1]}/tiles/{{z}}/{{x}}/{{y}}.png"}
    log = (tmp_path / "server.log").open("w")
    proc = subprocess.Popen([sys.executable, "-c", CONFIG_SERVER, settings.config_path, str(port)],
                            cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        def up() -> bool:
            try:
                with urllib.request.urlopen(base + "/api/v1/config", timeout=1) as r:
                    return json.loads(r.read())["dashboard"]["tile_url"].startswith("http://127.0.0.1")
            except OSError:
                return False

        wait_for(up, 30, "the server with /api/v1/config")
        page, problems = open_page(browser, base + "/", {"width": 1280, "height": 800})
        page.wait_for_selector("#map[data-minute] circle.ship", timeout=15_000)
        page.wait_for_function(
            "() => [...document.querySelectorAll('#map g.tiles image')].length > 0", timeout=10_000)
        n_images = page.locator("#map g.tiles image").count()
        wait_for(lambda: len(set(requested)) >= n_images, 10, "the tile requests")
        # Every tile asked for is at one zoom and covers the area (slippy-map tile numbers of its bbox).
        zooms = {z for z, _, _ in requested}
        assert len(zooms) == 1
        z = zooms.pop()
        assert 6 <= z <= 14

        def tile_of(lon: float, lat: float) -> tuple[int, int]:
            n = 2 ** z
            phi = math.radians(lat)
            return int((lon + 180) / 360 * n), int((1 - math.asinh(math.tan(phi)) / math.pi) / 2 * n)

        (x0, y1), (x1, y0) = tile_of(BBOX[0], BBOX[1]), tile_of(BBOX[2], BBOX[3])
        xs = {x for _, x, _ in requested}
        ys = {y for _, _, y in requested}
        assert set(range(x0, x1 + 1)) <= xs and set(range(y0, y1 + 1)) <= ys
        assert page.evaluate("document.querySelector('#map g.tiles image').getAttribute('href')").startswith(
            f"http://127.0.0.1:{tiles.server_address[1]}/tiles/{z}/")
        page.screenshot(path=str(tmp_path / "dashboard-tiles.png"))
        assert problems == []
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        log.close()
        tiles.shutdown()
        tiles.server_close()
        tile_thread.join(timeout=5)
