"""The dashboard in a real browser against a real server whose store is being fed.

Debian's chromium (``/usr/bin/chromium``, never a downloaded browser) driven by
Playwright loads ``/`` from ``deci serve`` on a free loopback port. While the
tests run, ``deci ingest`` replays simulated AIS (``deci simulate``) at 30x,
closing a minute every two seconds (for three minutes) into the same store. They check the Leaflet
map (one marker per stored ship, rings only on demand, the offline coastline of
every default area, zoom and pan), the ship panel against the API's JSON, the
honest feed state (stale banner within 2 x minute once the feed stops), the
headline's level, percentile sentence and trend against a context computed here
from the stored minutes, the overview of every area with the API's level, the
fixed colour scale against the stored minutes' percentiles, an alert inserted
into the store while the page is open (banner within 2 s, acknowledged per
browser), a phone viewport without overflow or overlapping labels, a clean
console, and /docs and /redoc with every request off the server blocked.
Screenshots of each state go to var/screenshots/ (gitignored).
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
import urllib.parse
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
SHOTS = PROJECT_ROOT / "var" / "screenshots"
DEFAULT_AREAS = ("messina", "solent", "socal", "boston")
MIN_BASELINE_MINUTES = 10   # the sparse history (a minute every 37 min) gives about 45 per local hour
BASELINE_DAYS = 28          # the default context.baseline_days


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

[context]
min_baseline_minutes = {MIN_BASELINE_MINUTES}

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
    # ln DECI around the simulated traffic's (about 5.4 to 6.2), so the replayed minutes land inside
    # their baseline and the levels vary
    hist_ln = rng.normal(5.9 + 0.4 * np.sin(history.hour.to_numpy() / 24 * 2 * np.pi), 0.35)
    hist_deci = np.exp(hist_ln)
    rows = [
        {"area": AREA, "minute": t, "deci": d, "ln_deci": float(np.log(d)), "n_ships": 12, "n_moving": 8,
         "n_no_length": 0, "n_no_interval": 0, "coord_mode": "degrees"}
        for t, d in zip(history, hist_deci, strict=True)
    ]
    with open_store(settings) as store:
        store.write(minutes_frame(rows))

    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    nmea = tmp_path / "sim.nmea"
    sim = subprocess.run(
        [sys.executable, "-m", "service", "simulate", "--config", str(cfg), "--area", AREA, "--seed", "3",
         "--start", replay_start.isoformat(), "--minutes", "90", "--speed", "0", "--out", str(nmea), "--quiet"],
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
        yield base, settings, procs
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
        yield stack[:2]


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


def wait_live(page) -> None:
    """Until the page has had a minute from the SSE feed (the replay's minutes are older than the wall clock,
    so until then the page rightly says the newest minute is not live)."""
    page.wait_for_function("() => document.getElementById('feed').dataset.state === 'live'", timeout=15_000)


def open_page(browser, url: str, viewport: dict):
    page = browser.new_page(viewport=viewport)
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console.{m.type}: {m.text}") if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))
    # a request cut by a reload or close of the page (net::ERR_ABORTED; the page itself aborts none) is no fault
    page.on("requestfailed", lambda r: problems.append(f"requestfailed: {r.url} {r.failure}")
            if not r.url.endswith("/stream") and "ERR_ABORTED" not in (r.failure or "") else None)
    page.goto(url)
    return page, problems


def shot(name: str) -> Path:
    SHOTS.mkdir(parents=True, exist_ok=True)
    return SHOTS / f"dashboard-{name}.png"


def api(base: str, path: str):
    with urllib.request.urlopen(base + path, timeout=10) as r:
        return json.loads(r.read())


def api_routes(base: str) -> set[str]:
    return set(api(base, "/openapi.json")["paths"])


MAP_STATE = """() => {
  const map = document.querySelector('[data-testid=map]');
  return {minute: map.getAttribute('data-minute'), ships: map.querySelectorAll('[data-mmsi]').length,
          rings: map.querySelectorAll('.leaflet-rings-pane path').length,
          header: document.getElementById('live-ln').getAttribute('data-minute')};
}"""


def test_dashboard_draws_ships_and_follows_the_live_feed(served, browser):
    base, settings, _ = served
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    page.wait_for_function("() => document.getElementById('feed').dataset.state === 'live'", timeout=15_000)
    assert page.is_hidden("[data-testid=stale-banner]")

    # One marker per stored ship of the minute shown; no ring until asked for. Read at once in the page
    # (the live feed may move the map on between two reads).
    state = page.evaluate(f"""() => ({{...({MAP_STATE})(),
        mmsi: Array.from(document.querySelectorAll('#map [data-mmsi]'), e => +e.dataset.mmsi)}})""")
    row, ships = stored_minute(settings, state["minute"])
    assert state["ships"] == len(ships) == row["n_ships"] > 0
    assert state["rings"] == 0
    assert set(state["mmsi"]) == set(ships["mmsi"].astype(int))
    page.check("#all-radii")
    # one ring per moving ship of the minute the map shows (the live feed may move it on meanwhile)
    deadline = time.monotonic() + 15.0
    while True:
        shown = page.get_attribute("#map", "data-minute")
        _, shown_ships = stored_minute(settings, shown)
        moving = int((np.isfinite(shown_ships["radius_deg"]) & (shown_ships["radius_deg"] > 0)).sum())
        rings = page.evaluate("() => document.querySelectorAll('#map .leaflet-rings-pane path').length")
        if rings == moving and page.get_attribute("#map", "data-minute") == shown:
            break
        assert time.monotonic() < deadline, f"{rings} rings drawn for {moving} moving ships of {shown}"
        page.wait_for_timeout(100)
    page.uncheck("#all-radii")

    # The live value follows a new minute from the SSE feed, and the map follows it too.
    first_minute = page.get_attribute("#live-ln", "data-minute")
    first_row, _ = stored_minute(settings, first_minute)
    assert page.inner_text("#live-ln") == f"{first_row['ln_deci']:.3f}"
    page.wait_for_function(
        "m => document.getElementById('live-ln').getAttribute('data-minute') !== m", arg=first_minute, timeout=15_000
    )
    new_minute = page.get_attribute("#live-ln", "data-minute")
    row, ships = stored_minute(settings, new_minute)
    assert pd.Timestamp(new_minute) > pd.Timestamp(first_minute)
    assert page.inner_text("#live-ln") == f"{row['ln_deci']:.3f}"
    assert page.inner_text("#live-ships") == str(row["n_ships"])
    assert page.get_attribute("#map", "data-minute") == new_minute
    assert page.evaluate(MAP_STATE)["ships"] == len(ships)

    # The colour scale is fixed per area: the 5th to 99th percentile of its stored ln DECI over the
    # 28 days before the window's end, stated in the legend.
    legend = page.locator("[data-testid=colour-scale]")
    end = pd.Timestamp(legend.get_attribute("data-end"))
    with open_store(settings, create=False) as store:
        window = store.read_minutes(AREA, start=(end - pd.Timedelta(days=BASELINE_DAYS)).to_pydatetime(),
                                    end=end.to_pydatetime())["ln_deci"].to_numpy(dtype=float)
    lo, hi = np.percentile(window, [5, 99])
    assert float(legend.get_attribute("data-lo")) == pytest.approx(lo, rel=1e-9)
    assert float(legend.get_attribute("data-hi")) == pytest.approx(hi, rel=1e-9)
    assert f"{lo:.2f} … {hi:.2f}" in legend.inner_text()
    assert "5th–99th percentile of this area's minutes in the last 28 days" in legend.inner_text()
    # The 24 h chart spans only the data it has: its first tick is within an hour of the first minute.
    assert page.locator("#series path.line-ln").count() == 1
    assert page.locator("#series-legend .swatch.ln").evaluate("e => getComputedStyle(e).backgroundColor") == \
        page.locator("#series path.line-ln").evaluate("e => getComputedStyle(e).stroke")
    ticks = page.eval_on_selector_all("#series g.axis text[text-anchor=middle]", "els => els.map(e => e.textContent)")
    assert all(t.endswith(":00") for t in ticks if ":" in t and "(" not in t)
    months = api(base, f"/api/v1/areas/{AREA}/monthly")["items"]
    assert page.locator("#heat rect.cell").count() > 24
    assert page.locator("#monthly tbody tr").count() == len(months)
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    page.screenshot(path=str(shot("laptop")), full_page=True)
    assert problems == []


def test_tap_on_a_ship_opens_its_panel_with_the_stored_values(served, browser):
    base, _, _ = served
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    wait_live(page)
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    panel = page.locator("[data-testid=ship-panel]")
    for attempt in range(3):  # bounded: a new minute without that ship may come between the read and the tap
        minute = page.get_attribute("#map", "data-minute")
        snap = api(base, f"/api/v1/areas/{AREA}/minutes/{minute}")
        props = {f["properties"]["mmsi"]: f["properties"] for f in snap["ships"]["features"]}
        # the ship with the largest radius: its panel has every value, and its ring is drawn alone
        mmsi = max(props, key=lambda m: props[m].get("radius_deg") or 0)
        tapped = page.evaluate("m => { const e = document.querySelector(`#map [data-mmsi='${m}']`); if (!e) "
                               "return false; e.dispatchEvent(new MouseEvent('click', {bubbles: true})); return true; }",
                               mmsi)
        try:
            assert tapped, f"ship {mmsi} of minute {minute} is not on the map"
            panel.wait_for(state="visible", timeout=5_000)
            break
        except (AssertionError, PlaywrightTimeout):
            if attempt == 2:
                raise
    # the panel follows each new minute: its fields and the map's minute are read at once
    shown = page.evaluate("""() => ({minute: document.getElementById('map').getAttribute('data-minute'),
      top: [...document.querySelectorAll('#map .ship-icon.top[data-mmsi]')].map(e => +e.dataset.mmsi),
      fields: Object.fromEntries([...document.querySelectorAll('[data-testid=ship-panel] dd[data-field]')]
        .map(d => [d.dataset.field, d.innerText]))})""")
    if shown["minute"] != minute:
        snap = api(base, f"/api/v1/areas/{AREA}/minutes/{shown['minute']}")
        props = {f["properties"]["mmsi"]: f["properties"] for f in snap["ships"]["features"]}
    p = props[mmsi]
    field = shown["fields"].__getitem__
    assert field("mmsi") == str(mmsi)
    assert field("sog_knots") == f"{p['sog_knots']:.1f} kn"
    assert field("k") == str(p["k"])
    radius_m = p["radius_deg"] * 6371000 * np.pi / 180
    assert f"{radius_m / 1852:.2f} NM" in field("radius") or f"{radius_m / 1852:.1f} NM" in field("radius")
    # share, neighbours and nearest ship: the snapshot's properties, which are checked here too
    deci = {m: max(q["deci"] or 0.0, 0.0) for m, q in props.items()}
    total = sum(deci.values())
    assert p["share"] == pytest.approx(deci[mmsi] / total if total > 0 else 0.0)
    assert field("share").split(" %")[0] == share_words(p["share"])
    top = [t["mmsi"] for t in snap["top"]]
    assert ("(no. " in field("share")) == (mmsi in top)
    xs = np.array([q["x_deg"] for q in props.values()])
    ys = np.array([q["y_deg"] for q in props.values()])
    inside = (xs - p["x_deg"]) ** 2 + (ys - p["y_deg"]) ** 2 <= p["radius_deg"] ** 2
    assert sorted(p["neighbours"]) == sorted(m for m, hit in zip(props, inside, strict=True) if hit and m != mmsi)
    assert field("neighbours") == (", ".join(map(str, p["neighbours"])) or "none")
    lon = {f["properties"]["mmsi"]: f["geometry"]["coordinates"] for f in snap["ships"]["features"]}
    near = min(haversine_m(lon[mmsi], c) for m, c in lon.items() if m != mmsi)
    assert p["nearest_m"] == pytest.approx(near, rel=1e-9)
    assert field("nearest_m") == km_nm_words(p["nearest_m"])
    # the largest contributors of the minute (its `top`) are the highlighted markers
    assert sorted(shown["top"]) == sorted(top)
    assert page.locator("#map .leaflet-rings-pane path").count() == 1
    page.screenshot(path=str(shot("ship-panel")))
    assert problems == []


def haversine_m(a: list[float], b: list[float]) -> float:
    """Great-circle metres between two (lon, lat) points on a sphere of 6 371 km."""
    lon1, lat1, lon2, lat2 = map(np.radians, (a[0], a[1], b[0], b[1]))
    h = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return float(2 * 6_371_000 * np.arcsin(np.sqrt(h)))


def share_words(share: float) -> str:
    """A share as the panel writes it (before " %")."""
    p = share * 100
    return ">99.9" if 99.95 <= p < 100 else "<0.1" if 0 < p < 0.1 else f"{p:.{0 if p >= 10 else 1}f}"


def km_nm_words(m: float) -> str:
    """A distance as the panel writes it: metres or km, and nautical miles (1 852 m)."""
    metric = f"{js_round(m)} m" if m < 1000 else f"{m / 1000:.{2 if m < 10_000 else 1}f} km"
    return f"{metric} ({m / 1852:.{2 if m < 18_520 else 1}f} NM)"


def test_zoom_and_pan_change_the_view_and_every_default_area_has_its_coastline(served, browser, tmp_path):
    from matplotlib.path import Path as MplPath

    from service.dashboard.coastline import COASTLINE_DIR

    _, settings, _ = served
    # A server over the same store with the default areas (their polygons from config/default.toml).
    cfg = tmp_path / "areas.toml"
    defaults = load_settings(PROJECT_ROOT / "config" / "default.toml")
    lines = [f'[store]\ndata_dir = "{settings.data_dir}"\ndatabase_url = "{settings.store.database_url}"\n']
    for a in defaults.areas:
        shape = (f"bbox = [{', '.join(map(str, a.bbox))}]" if a.bbox else f'geojson = "{defaults.geojson_path(a)}"')
        lines.append(f'[[areas]]\nname = "{a.name}"\n{shape}\ntimezone = "{a.timezone}"\n')
    cfg.write_text("\n".join(lines), encoding="utf-8")
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    log = (tmp_path / "server.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--config", str(cfg), "--host", "127.0.0.1",
                             "--port", str(port)], cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: _answers(base + "/healthz"), 30, "deci serve to answer /healthz")
        page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
        page.wait_for_selector("[data-testid=map] [data-testid=coastline] path", timeout=15_000)
        for name in DEFAULT_AREAS:
            assert name in {a.name for a in defaults.areas}
            page.select_option("[data-testid=area]", name)
            page.wait_for_function("() => document.querySelector('[data-testid=coastline] path')", timeout=10_000)
            page.wait_for_timeout(300)
            assert page.locator("[data-testid=map] [data-testid=coastline] path").count() >= 1
            if name != AREA:  # an area nothing feeds never says live (messina is fed by the stack's worker)
                page.wait_for_function("() => !document.querySelector('[data-testid=stale-banner]').hidden", timeout=5_000)
                assert page.get_attribute("#feed", "data-state") != "live"
            page.screenshot(path=str(shot(f"coastline-{name}")))
        # The shipped coastline is land where land is and sea where sea is (independent check points).
        messina = json.loads((COASTLINE_DIR / "messina.geojson").read_text())
        land = [MplPath(np.array(f["geometry"]["coordinates"][0])) for f in messina["features"]]
        inland = [(15.85, 38.15), (15.45, 38.15)]   # Aspromonte (Calabria), Peloritani (Sicily)
        at_sea = [(15.55, 38.05), (15.50, 38.35)]   # mid-strait, the Tyrrhenian north of Capo Peloro
        assert all(any(p.contains_point(pt) for p in land) for pt in inland)
        assert not any(any(p.contains_point(pt) for p in land) for pt in at_sea)

        page.select_option("[data-testid=area]", "messina")
        page.wait_for_selector("[data-testid=coastline] path", timeout=10_000)
        page.wait_for_timeout(500)
        view = "() => [document.querySelector('[data-testid=coastline] path').getAttribute('d')," \
               " document.querySelector('.leaflet-map-pane').style.transform," \
               " document.querySelector('[data-testid=scale]').textContent]"
        before = page.evaluate(view)
        page.click(".leaflet-control-zoom-in")
        page.wait_for_function("v => document.querySelector('[data-testid=scale]').textContent !== v", arg=before[2],
                               timeout=5_000)
        zoomed = page.evaluate(view)
        assert zoomed[0] != before[0] and zoomed[2] != before[2]
        box = page.locator("#map").bounding_box()
        assert box is not None
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(cx, cy)
        page.mouse.down()
        page.mouse.move(cx - 120, cy - 60, steps=8)
        page.mouse.up()
        page.wait_for_timeout(400)
        panned = page.evaluate(view)
        assert panned[1] != zoomed[1]
        page.screenshot(path=str(shot("zoomed-panned")))
        assert problems == []
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        log.close()


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1) as r:
            return r.status == 200
    except OSError:
        return False


def test_area_switch_shows_one_minute_in_header_and_map(served, browser):
    base, _, _ = served
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    page.select_option("[data-testid=area]", "quiet")
    page.wait_for_function("() => !document.getElementById('series-empty').hidden", timeout=10_000)
    assert page.locator("#map [data-mmsi]").count() == 0
    assert page.inner_text("#live-ln") == "–"
    page.wait_for_function("() => document.getElementById('feed').dataset.state === 'no-source'", timeout=5_000)
    assert "nothing has fed quiet" in page.inner_text("[data-testid=stale-banner]")
    page.screenshot(path=str(shot("no-source")))
    page.select_option("[data-testid=area]", AREA)
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    # Sampled for a few seconds while minutes arrive: whenever both show a minute it is the same one.
    seen = 0
    for _ in range(25):
        s = page.evaluate(MAP_STATE)
        if s["minute"] and s["header"]:
            assert s["minute"] == s["header"]
            seen += 1
        page.wait_for_timeout(200)
    assert seen > 0
    assert problems == []


def independent_context(settings, minute: str) -> dict:
    """The context of a stored minute computed here from the store's rows (issue 12's definition).

    Baseline: the area's stored minutes of the same Europe/Rome hour in ``[m - 28 d, m)``; percentile
    the mid-rank of m's ln DECI among them; level by ``min_baseline_minutes`` and 90 / 99; trend: m's
    ln DECI minus the mean of the stored minutes in ``[m - 15 min, m)``.
    """
    m = pd.Timestamp(minute)
    with open_store(settings, create=False) as store:
        rows = store.read_minutes(AREA, start=(m - pd.Timedelta(days=BASELINE_DAYS)).to_pydatetime(),
                                  end=(m + pd.Timedelta(minutes=1)).to_pydatetime())
    t = pd.to_datetime(rows["minute"], utc=True)
    ln = rows["ln_deci"].to_numpy(dtype=float)
    x = float(ln[(t == m).to_numpy()][0])
    earlier = (t < m).to_numpy()
    hours = t.dt.tz_convert("Europe/Rome").dt.hour.to_numpy()
    hour = m.tz_convert("Europe/Rome").hour
    base = ln[earlier & (hours == hour)]
    n = int(base.size)
    pct = 100.0 * (np.sum(base < x) + 0.5 * np.sum(base == x)) / n if n else None
    level = ("unknown" if n < MIN_BASELINE_MINUTES else "high" if pct >= 99 else "elevated" if pct >= 90 else "normal")
    recent = ln[earlier & (t >= m - pd.Timedelta(minutes=15)).to_numpy()]
    trend = x - float(recent.mean()) if recent.size else None
    return {"percentile": pct, "level": level, "baseline_minutes": n, "trend_15m": trend, "hour": hour}


def api_context(base: str, minute: str) -> dict:
    """The context /minutes?context=true gives for one minute."""
    m = pd.Timestamp(minute)
    q = urllib.parse.urlencode({"start": m.isoformat(), "end": (m + pd.Timedelta(minutes=1)).isoformat(), "context": "true"})
    items = api(base, f"/api/v1/areas/{AREA}/minutes?{q}")["items"]
    assert len(items) == 1
    return items[0]["context"]


def js_round(x: float) -> int:
    return int(np.floor(x + 0.5))


def trend_words(t: float) -> str:
    arrow = "↑" if t > 0.05 else "↓" if t < -0.05 else "→"
    return f"{arrow} {'+' if t >= 0 else '−'}{abs(t):.2f}"


HEADLINE = """() => ({minute: document.getElementById('live-ln').getAttribute('data-minute'),
  level: document.querySelector('[data-testid=level]').dataset.level,
  word: document.querySelector('[data-testid=level] .level-word').textContent,
  percentile: document.getElementById('percentile').textContent,
  trend: document.getElementById('trend').textContent,
  explain: document.getElementById('explain').textContent})"""


def test_headline_says_the_level_percentile_and_trend_of_the_minute_shown(served, browser):
    base, settings, _ = served
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    checked = set()
    levels = set()
    # several minutes as they arrive: each one's headline read at once, then checked
    for _ in range(3):
        page.wait_for_function("seen => { const m = document.getElementById('live-ln').getAttribute('data-minute');"
                               " return m && !seen.includes(m); }", arg=sorted(checked), timeout=15_000)
        h = page.evaluate(HEADLINE)
        checked.add(h["minute"])
        want = independent_context(settings, h["minute"])
        got = api_context(base, h["minute"])
        assert got["level"] == want["level"] and got["baseline_minutes"] == want["baseline_minutes"]
        assert h["level"] == want["level"] == h["word"]
        levels.add(h["level"])
        hours = f"{want['hour']:02d}:00–{(want['hour'] + 1) % 24:02d}:00"
        days = api(base, "/api/v1/config")["context"][AREA]["baseline_days"]
        window = f"in the last {days} days"
        if want["level"] == "unknown":
            assert h["percentile"] == (f"Not enough history to compare yet: {want['baseline_minutes']} stored {hours} "
                                       f"minutes {window}.")
        else:
            assert got["percentile"] == pytest.approx(want["percentile"])
            assert h["percentile"] == f"Higher than {js_round(want['percentile'])} % of {hours} minutes {window}."
        assert got["trend_15m"] == pytest.approx(want["trend_15m"])
        assert h["trend"] == trend_words(want["trend_15m"]) + " in 15 min"
        snap = api(base, f"/api/v1/areas/{AREA}/minutes/{h['minute']}")
        assert snap["explanation"] and h["explain"] == snap["explanation"]
    wait_live(page)
    page.screenshot(path=str(shot("headline")))
    assert levels <= {"normal", "elevated", "high"}
    assert problems == []


def test_overview_lists_every_area_with_the_level_the_api_reports(served, browser):
    base, settings, _ = served
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    page.wait_for_selector("[data-testid=overview] .ov-item[data-minute]:not([data-minute=''])", timeout=10_000)
    items = page.eval_on_selector_all(
        "[data-testid=overview] .ov-item",
        "els => els.map(e => ({area: e.dataset.area, level: e.dataset.level, minute: e.dataset.minute,"
        " text: e.innerText}))")
    assert sorted(it["area"] for it in items) == sorted(a.name for a in settings.areas)
    by_area = {it["area"]: it for it in items}
    fed = by_area[AREA]
    assert fed["level"] == api_context(base, fed["minute"])["level"] == independent_context(settings, fed["minute"])["level"]
    row, _ = stored_minute(settings, fed["minute"])
    assert f"{row['ln_deci']:.2f}" in fed["text"] and f"{row['n_ships']} ships" in fed["text"]
    quiet = by_area["quiet"]
    assert quiet["level"] == "unknown" and quiet["minute"] == "" and "nothing stored" in quiet["text"]
    assert [i for i in api(base, "/api/v1/overview")["items"] if i["area"] == "quiet"][0]["context"] is None
    wait_live(page)
    page.screenshot(path=str(shot("overview")))
    page.locator("[data-testid=overview] .ov-item[data-area=quiet]").click()
    page.wait_for_function("() => document.querySelector('[data-testid=area]').value === 'quiet'", timeout=5_000)
    page.wait_for_function("() => document.querySelector('.ov-item[aria-current=true]').dataset.area === 'quiet'",
                           timeout=5_000)
    assert page.get_attribute("[data-testid=level]", "data-level") == "unknown"
    page.locator(f"[data-testid=overview] .ov-item[data-area={AREA}]").click()
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    assert problems == []


def insert_alert(settings, alert: dict, event_type: str | None) -> None:
    """An ``alerts`` row (and an ``alert_events`` row of ``event_type``) as the worker's monitor writes them."""
    import sqlalchemy as sa

    from service.store import schema as store_schema

    t = {k: (pd.Timestamp(v).to_pydatetime() if v else None)
         for k, v in alert.items() if k in ("opened_minute", "closed_minute", "peak_minute", "updated_at")}
    engine = sa.create_engine(settings.store.database_url)
    try:
        with engine.begin() as conn:
            conn.execute(store_schema.alerts.insert().values(
                id=alert["id"], area=alert["area"], rule=alert["rule"], state=alert["state"],
                peak_ln_deci=alert["peak_ln_deci"], peak_percentile=alert["peak_percentile"],
                top=json.dumps(alert["top"]), **t))
            if event_type:
                conn.execute(store_schema.alert_events.insert().values(
                    event_id=f"evt_{alert['id']}_{event_type}", alert_id=alert["id"], area=alert["area"],
                    type=event_type, minute=t["peak_minute"], data=json.dumps(alert),
                    created_at=datetime.now(UTC)))
    finally:
        engine.dispose()


def test_an_alert_stored_while_the_page_is_open_shows_its_banner_within_2_s(served, browser):
    base, settings, _ = served
    now = pd.Timestamp(datetime.now(UTC)).floor("min")
    old = {"id": "al_history0001", "area": AREA, "rule": "messina-high", "state": "closed",
           "opened_minute": (now - pd.Timedelta(days=2)).isoformat(), "closed_minute": (now - pd.Timedelta(days=2, minutes=-20)).isoformat(),
           "peak_minute": (now - pd.Timedelta(days=2, minutes=-5)).isoformat(), "peak_ln_deci": 6.8,
           "peak_percentile": 99.6, "top": [], "updated_at": now.isoformat()}
    insert_alert(settings, old, None)
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    page.wait_for_function("() => document.getElementById('feed').dataset.state === 'live'", timeout=15_000)
    page.wait_for_selector(f"#alert-list li[data-alert={old['id']}].closed", timeout=5_000)
    banner = page.locator("[data-testid=alert-banner]")
    assert banner.is_hidden()   # a closed alert is history, not a banner

    minute = page.get_attribute("#map", "data-minute")
    alert = {"id": "al_live00000001", "area": AREA, "rule": "messina-elevated", "state": "open",
             "opened_minute": minute, "closed_minute": None, "peak_minute": minute, "peak_ln_deci": 6.25,
             "peak_percentile": 97.5, "top": [], "updated_at": datetime.now(UTC).isoformat()}
    started = time.monotonic()
    insert_alert(settings, alert, "alert.opened")
    page.wait_for_selector(f"[data-testid=alert-banner] [data-alert={alert['id']}]", state="visible", timeout=5_000)
    elapsed = time.monotonic() - started
    assert elapsed <= 2.0, f"banner after {elapsed:.2f} s"
    text = banner.inner_text()
    assert "messina-elevated" in text and "peak ln DECI 6.25" in text and "higher than 98 %" in text
    page.wait_for_selector(f"#alert-list li[data-alert={alert['id']}].open", timeout=5_000)
    assert page.locator("#alert-list li").count() == 2
    page.wait_for_selector(f"[data-testid=overview] .ov-item[data-area={AREA}][data-alerts='1']", timeout=20_000)
    page.screenshot(path=str(shot("alert-banner")))

    page.click(f"[data-testid=alert-banner] button[data-ack={alert['id']}]")
    assert banner.is_hidden()
    page.reload()
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    page.wait_for_selector(f"#alert-list li[data-alert={alert['id']}].open", timeout=5_000)
    page.wait_for_selector(f"[data-testid=overview] .ov-item[data-area={AREA}][data-alerts='1']", timeout=10_000)
    assert banner.is_hidden()   # acknowledged in this browser; the alert itself is still open
    assert "acknowledged here" in page.inner_text(f"#alert-list li[data-alert={alert['id']}]")
    assert api(base, f"/api/v1/alerts/{alert['id']}")["state"] == "open"
    wait_live(page)
    assert banner.is_hidden()
    page.screenshot(path=str(shot("alert-acknowledged")))
    # another browser has not acknowledged it
    other, more = open_page(browser, base + "/", {"width": 1400, "height": 900})
    other.wait_for_selector(f"[data-testid=alert-banner] [data-alert={alert['id']}]", state="visible", timeout=10_000)
    other.close()
    assert problems == [] and more == []


PHONE_CHECK = """() => {
  const W = window.innerWidth, out = [];
  const clipped = e => { for (let p = e.parentElement; p && p !== document.body; p = p.parentElement) {
      const o = getComputedStyle(p).overflowX; if (o !== 'visible') return true; } return false; };
  for (const e of document.querySelectorAll('body *')) {
    const r = e.getBoundingClientRect();
    if (!r.width || !r.height || clipped(e)) continue;
    if (r.left < -1 || r.right > W + 1) out.push(e.tagName + '#' + e.id + '.' + e.className + ' ' + r.left + '..' + r.right);
  }
  return out;
}"""

OVERLAP = """([a, b]) => {
  const A = document.querySelector(a).getBoundingClientRect(), B = document.querySelector(b).getBoundingClientRect();
  return !(A.right <= B.left || B.right <= A.left || A.bottom <= B.top || B.bottom <= A.top);
}"""


NO_OVERLAP = """sel => {
  const els = [...document.querySelectorAll(sel)].filter(e => e.getBoundingClientRect().width > 0), out = [];
  for (let i = 0; i < els.length; i++) for (let j = i + 1; j < els.length; j++) {
    const A = els[i].getBoundingClientRect(), B = els[j].getBoundingClientRect();
    if (!(A.right <= B.left + 0.5 || B.right <= A.left + 0.5 || A.bottom <= B.top + 0.5 || B.bottom <= A.top + 0.5))
      out.push((els[i].id || els[i].className) + ' / ' + (els[j].id || els[j].className));
  }
  return out;
}"""


def test_phone_viewport_has_no_overflow_and_no_overlapping_labels(served, browser):
    base, _, _ = served
    page, problems = open_page(browser, base + "/", {"width": 390, "height": 844})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    page.wait_for_selector("#heat rect.cell", timeout=10_000)
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    assert page.evaluate(PHONE_CHECK) == []
    # scale bar inside the map and clear of the attribution; labels inside their charts
    map_box = page.locator("#map").bounding_box()
    scale = page.locator("[data-testid=scale]").bounding_box()
    assert map_box and scale and scale["x"] >= map_box["x"] and scale["x"] + scale["width"] <= map_box["x"] + map_box["width"]
    assert not page.evaluate(OVERLAP, ["[data-testid=scale]", ".leaflet-control-attribution"])
    for svg in ("#heat", "#series"):
        box = page.locator(svg).bounding_box()
        assert box is not None
        for t in page.eval_on_selector_all(f"{svg} text", "els => els.map(e => { const r = e.getBoundingClientRect();"
                                           " return [r.left, r.right, e.textContent]; })"):
            assert box["x"] - 1 <= t[0] and t[1] <= box["x"] + box["width"] + 1, f"{svg} label {t[2]!r} clipped"
    # the rotated "ln DECI" axis title does not touch the tick labels
    title = page.evaluate("() => { const t = [...document.querySelectorAll('#series text')].find(e => e.textContent"
                          " === 'ln DECI').getBoundingClientRect(); return [t.left, t.right]; }")
    ticks = page.eval_on_selector_all("#series g.axis text[text-anchor=end]",
                                      "els => els.map(e => e.getBoundingClientRect().left)")
    assert ticks and title[1] <= min(ticks)
    # the headline's labels, the overview's tiles and an alert banner's parts do not overlap each other
    for group in ("#headline .head-row [data-testid=level], #headline .big > *",
                  "[data-testid=overview] .ov-item",
                  "[data-testid=alert-banner] .alert-row > *"):
        assert page.evaluate(NO_OVERLAP, group) == [], group
    # headers of the monthly table stay on one line
    line = page.evaluate("() => parseFloat(getComputedStyle(document.querySelector('#monthly th')).lineHeight) || 20")
    assert max(page.eval_on_selector_all("#monthly th", "els => els.map(e => e.getBoundingClientRect().height)")) < 2.2 * line
    # a tap opens the panel on a phone too
    page.locator("#map [data-mmsi]").first.dispatch_event("click")
    page.locator("[data-testid=ship-panel]").wait_for(state="visible", timeout=5_000)
    wait_live(page)
    assert page.evaluate(PHONE_CHECK) == []
    page.screenshot(path=str(shot("phone")), full_page=True)
    assert problems == []


def test_docs_and_redoc_render_with_the_network_blocked(served, browser):
    base, _, _ = served
    for path, ready in (("/docs", ".swagger-ui .info .title"), ("/redoc", "h1")):
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        outside: list[str] = []
        problems: list[str] = []
        page.on("console", lambda m, p=problems: p.append(m.text) if m.type == "error" else None)

        def block(route, request, out=outside) -> None:
            if request.url.startswith(base):
                route.continue_()
            else:
                out.append(request.url)
                route.abort()

        page.route("**/*", block)
        page.goto(base + path)
        page.wait_for_selector(ready, timeout=20_000)
        assert "DECI API" in page.inner_text(ready)
        # ReDoc's sidebar credit links a logo on its vendor's site: the one outside request, blocked, harmless
        assert [u for u in outside if not u.endswith("/redoc/logo-mini.svg")] == []
        assert [m for m in problems if "ERR_FAILED" not in m or path != "/redoc"] == []
        page.screenshot(path=str(shot(path.strip("/"))))
        page.close()

def test_dashboard_with_an_api_key_passes_the_token_to_every_request(served_with_key, browser):
    base, settings = served_with_key
    with pytest.raises(urllib.error.HTTPError) as denied:
        urllib.request.urlopen(f"{base}/api/v1/areas", timeout=5)
    assert denied.value.code == 401
    page, problems = open_page(browser, base + "/?access_token=" + TOKEN, {"width": 1280, "height": 800})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    state = page.evaluate(MAP_STATE)
    _, ships = stored_minute(settings, state["minute"])
    assert state["ships"] == len(ships)
    page.wait_for_selector("[data-testid=coastline] path", timeout=10_000)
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
    # the per-area context settings as proposed for /config (baseline_days says the percentile's window)
    return {"dashboard": {"tile_url": settings.dashboard.tile_url},
            "context": {a.name: {"baseline_days": 21} for a in settings.areas}}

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

    _, settings, _ = served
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
        page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
        page.wait_for_function(
            "() => document.querySelectorAll('#map img.leaflet-tile-loaded').length > 0", timeout=10_000)
        page.wait_for_timeout(500)
        n_images = len(set(page.eval_on_selector_all("#map img.leaflet-tile", "els => els.map(e => e.src)")))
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
        assert page.evaluate("document.querySelector('#map img.leaflet-tile').src").startswith(
            f"http://127.0.0.1:{tiles.server_address[1]}/tiles/{z}/")
        # with the context settings in /config the percentile sentence names its window
        sentence = page.inner_text("#percentile")
        assert re.fullmatch(r"(Higher than \d+ % of|Not enough history to compare yet: \d+ stored) "
                            r"\d\d:00–\d\d:00 minutes? in the last 21 days\.", sentence), sentence
        assert "last 21 days" in page.inner_text("[data-testid=colour-scale]")
        page.screenshot(path=str(shot("tiles")))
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


@pytest.mark.slow  # waits 2 x minute of wall time for the feed to go stale
def test_stopping_the_feed_greys_the_headline_and_shows_the_stale_banner(served, browser):
    """Last in the module: it stops the stack's live worker."""
    base, _, procs = served
    page, problems = open_page(browser, base + "/", {"width": 1400, "height": 900})
    page.wait_for_selector("#map[data-minute] [data-mmsi]", timeout=15_000)
    worker = procs[1]
    worker.terminate()
    worker.wait(timeout=10)
    stopped = time.monotonic()
    page.wait_for_function("() => !document.querySelector('[data-testid=stale-banner]').hidden", timeout=135_000)
    assert time.monotonic() - stopped <= 2 * 60 + 5
    assert "Not live" in page.inner_text("[data-testid=stale-banner]")
    assert page.get_attribute("#feed", "data-state") != "live"
    assert "stale" in page.get_attribute("#headline", "class")
    page.screenshot(path=str(shot("stale")))
    assert problems == []
