"""The dashboard in a real browser against a real server whose store is being fed.

Debian's chromium (``/usr/bin/chromium``, never a downloaded browser) driven by
Playwright loads ``/`` from ``deci serve`` on a free loopback port. While the
test runs, a writer thread appends one minute at a time through
``Store.write``: ships placed in the area, radii from Eq. 25-26
(``ingest.radius.search_radii``) and DECI from the engine. The test checks that
the ships of the minute shown are drawn (one SVG circle per ship), that the
live value follows a new minute, that the console stays clean (also for an
area with no data) and saves screenshots at laptop and wall-display sizes.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ingest.radius import nearest_other_distance, search_radii
from service.engine import compute_deci, ln_deci
from service.settings import load_settings
from service.store import open_store

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
AREA = "messina"
BBOX = (15.45, 37.90, 15.80, 38.35)
PROJECT_ROOT = Path(__file__).resolve().parents[2]
FEED_INTERVAL_S = 1.5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def snapshot_frames(rng: np.random.Generator, minute: pd.Timestamp, n: int):
    """One minute of ``n`` ships in the area: the ship rows and the minute row, through the engine."""
    lon = rng.uniform(BBOX[0] + 0.02, BBOX[2] - 0.02, n)
    lat = rng.uniform(BBOX[1] + 0.02, BBOX[3] - 0.02, n)
    sog = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(2, 18, n))
    length = rng.uniform(15, 220, n)
    interval = np.where(sog > 0, 10.0, 180.0)
    radius = search_radii(lon, lat, sog, interval, length)
    res = compute_deci(np.column_stack((lon, lat)), radius)
    ships = pd.DataFrame(
        {
            "area": AREA,
            "minute": pd.DatetimeIndex([minute] * n),
            "mmsi": (247_000_000 + rng.choice(5000, n, replace=False)).astype(np.int64),
            "lon": lon,
            "lat": lat,
            "x_deg": lon,
            "y_deg": lat,
            "sog_knots": sog,
            "ship_class": "A",
            "length_m": length,
            "interval_s": interval,
            "d_min_deg": nearest_other_distance(lon, lat),
            "radius_deg": radius,
            "k": res.neighbours.astype(np.int64),
            "entropy": res.entropy,
            "deci": res.values,
        }
    )
    row = {
        "area": AREA,
        "minute": minute,
        "deci": float(res.index),
        "ln_deci": ln_deci(float(res.index)),
        "n_ships": n,
        "n_moving": int(np.count_nonzero(radius > 0)),
        "coord_mode": "degrees",
    }
    return ships, row


def minutes_frame(rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows)
    frame["minute"] = pd.to_datetime(frame["minute"], utc=True)
    return frame


class Feeder(threading.Thread):
    """Appends one minute every ``FEED_INTERVAL_S`` through ``Store.write`` until stopped (bounded)."""

    def __init__(self, settings, first_minute: pd.Timestamp, last_value: float, max_minutes: int = 200) -> None:
        super().__init__(daemon=True)
        self.settings = settings
        self.next_minute = first_minute
        self.last_value = last_value
        self.max_minutes = max_minutes
        self.stop_event = threading.Event()
        self.written: dict[str, dict] = {}
        self.lock = threading.Lock()
        self.error: BaseException | None = None
        self.rng = np.random.default_rng(11)

    def run(self) -> None:
        try:
            with open_store(self.settings) as store:
                for _ in range(self.max_minutes):
                    if self.stop_event.wait(FEED_INTERVAL_S):
                        return
                    # a clearly different value each minute, so a change is visible at 3 decimals
                    for _attempt in range(50):
                        ships, row = snapshot_frames(self.rng, self.next_minute, int(self.rng.integers(6, 30)))
                        if abs(row["ln_deci"] - self.last_value) > 0.01:
                            break
                    store.write(minutes_frame([row]), ships)
                    with self.lock:
                        self.written[row["minute"].isoformat()] = row
                    self.last_value = row["ln_deci"]
                    self.next_minute += pd.Timedelta(minutes=1)
        except BaseException as exc:  # reported by the test
            self.error = exc


@pytest.fixture(scope="module")
def chromium_path() -> Path:
    if not CHROMIUM.exists():
        pytest.skip(f"Debian's chromium is not installed at {CHROMIUM} (`make browser` or apt-get install chromium)")
    return CHROMIUM


@pytest.fixture
def served(tmp_path, chromium_path):
    """A store with 24 h of minutes (and 3 months of sparse history), `deci serve` on it, a live feeder."""
    var = tmp_path / "var"
    cfg = tmp_path / "deci.toml"
    cfg.write_text(
        f"""
[store]
data_dir = "{var}"
database_url = "sqlite:///{var / 'deci.sqlite'}"

[api]
stream_poll_s = 0.2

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
    history = pd.date_range(now - pd.Timedelta(days=92), now - pd.Timedelta(days=1), freq="37min")
    hist_deci = rng.lognormal(0.8 + 0.5 * np.sin(history.hour.to_numpy() / 24 * 2 * np.pi), 0.2)
    rows = [
        {"area": AREA, "minute": t, "deci": d, "ln_deci": float(np.log(d)), "n_ships": 12, "n_moving": 8,
         "coord_mode": "degrees"}
        for t, d in zip(history, hist_deci, strict=True)
    ]
    ship_frames = []
    for t in pd.date_range(now - pd.Timedelta(hours=24), now, freq="3min", inclusive="left"):
        ships, row = snapshot_frames(rng, t, int(rng.integers(5, 25)))
        ship_frames.append(ships)
        rows.append(row)
    last = rows[-1]
    with open_store(settings) as store:
        store.write(minutes_frame(rows), pd.concat(ship_frames, ignore_index=True))

    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    log = (tmp_path / "server.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "serve", "--config", str(cfg), "--host", "127.0.0.1", "--port", str(port)],
        cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        try:
            with urllib.request.urlopen(base + "/healthz", timeout=1) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            log.close()
            pytest.fail(f"deci serve did not come up: {(tmp_path / 'server.log').read_text()[-2000:]}")
        time.sleep(0.1)

    feeder = Feeder(settings, first_minute=now, last_value=last["ln_deci"])
    with feeder.lock:
        feeder.written[last["minute"].isoformat()] = last
    feeder.start()
    try:
        yield base, feeder
    finally:
        feeder.stop_event.set()
        feeder.join(timeout=10)
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        log.close()
    assert feeder.error is None, feeder.error


@pytest.fixture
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
    base, feeder = served
    page, problems = open_page(browser, base + "/", {"width": 1366, "height": 768})
    page.wait_for_selector("#map[data-minute] circle.ship", timeout=15_000)

    # The ships drawn are exactly the ships stored for the minute the map shows.
    state = page.evaluate(MAP_STATE)
    with feeder.lock:
        shown = feeder.written.get(pd.Timestamp(state["minute"]).isoformat())
    assert shown is not None, f"map shows {state['minute']}, which the test never wrote"
    assert state["ships"] == shown["n_ships"]
    assert state["radii"] == shown["n_moving"]

    # The live value follows a new minute from the SSE feed.
    first_minute = page.get_attribute("#live-ln", "data-minute")
    first_text = page.inner_text("#live-ln")
    page.wait_for_function(
        "m => document.getElementById('live-ln').getAttribute('data-minute') !== m", arg=first_minute, timeout=15_000
    )
    new_minute = page.get_attribute("#live-ln", "data-minute")
    with feeder.lock:
        row = feeder.written[pd.Timestamp(new_minute).isoformat()]
    assert pd.Timestamp(new_minute) > pd.Timestamp(first_minute)
    assert page.inner_text("#live-ln") == f"{row['ln_deci']:.3f}" != first_text
    assert page.inner_text("#live-ships") == f"{row['n_ships']} ships"
    # ... and the map follows it too.
    page.wait_for_function(
        "m => document.getElementById('map').getAttribute('data-minute') === m", arg=new_minute, timeout=10_000
    )
    assert page.evaluate(MAP_STATE)["ships"] == row["n_ships"]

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
