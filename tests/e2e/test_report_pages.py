"""The report pages in a real browser: printed to PDF by Chromium and on a phone's width.

Debian's chromium (``/usr/bin/chromium``) prints the single-area report and the comparison report
(headless ``--print-to-pdf``); poppler's ``pdfinfo``, ``pdftotext`` and ``pdftoppm`` read the PDF back:
A4 pages, each chart's title and caption on the same page (a chart is never split), no text past the
page's edge, and no dark page backgrounds in the rendered pages. Playwright opens the same files at
390 px: the page does not scroll sideways, the wide tables scroll inside their box and the charts scale
to the width.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from service import reports, reports_areas
from service.risk.alerts import Episode
from service.settings import load_settings
from service.store import open_store
from tests import config_files

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
POPPLER = ("pdfinfo", "pdftotext", "pdftoppm")
A4_PT = (595.0, 842.0)
TZ = "Europe/Rome"
FEB = reports.Period.month("2016-02")


@pytest.fixture(scope="module")
def chromium_path() -> Path:
    if not CHROMIUM.exists():
        pytest.skip(f"Debian's chromium is not installed at {CHROMIUM} (`make browser` or apt-get install chromium)")
    return CHROMIUM


@pytest.fixture(scope="module")
def poppler() -> None:
    missing = [tool for tool in POPPLER if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"poppler-utils is not installed ({', '.join(missing)} missing; apt-get install poppler-utils)")


@pytest.fixture(scope="module")
def pages(tmp_path_factory) -> dict[str, Path]:
    """A partial February of two areas with an alert episode, and both reports of it."""
    tmp = tmp_path_factory.mktemp("pages")
    areas = [{"name": "messina", "bbox": config_files.MESSINA_BBOX, "timezone": TZ}, config_files.SOLENT]
    settings = load_settings(config_files.write_config(tmp, areas))
    rng = np.random.default_rng(2)
    frames = []
    for area, seed in (("messina", 0.0), ("solent", 3.0)):
        t = pd.date_range("2016-01-01", "2016-02-20", freq="13min", tz="UTC", inclusive="left")
        t = t[~np.isin(t.day, [5, 6])]
        deci = rng.lognormal(1.0 + seed, 0.5, len(t))
        frames.append(pd.DataFrame({"area": area, "minute": t, "deci": deci, "ln_deci": np.log(deci),
                                    "n_ships": rng.integers(2, 40, len(t)), "n_moving": rng.integers(0, 2, len(t)),
                                    "n_no_length": 0, "n_no_interval": 0,
                                    "coord_mode": "degrees"}))
    stats = pd.DataFrame({"source": "replay:long-file-name-of-a-feed.nmea", "minute": pd.to_datetime(["2016-02-03T10:00Z"]),
                          "messages": [123456], "positions": [120000], "statics": [3000], "duplicates": [400],
                          "late": [56], "rejected": [2000],
                          "rejects_json": ['{"bad_checksum": 1500, "not_ais": 300, "bad_mmsi": 150, "bad_time": 50}']})
    top = ({"mmsi": 247000001, "share": 0.7, "neighbours": [247000002], "nearest_m": 90.0, "sog_knots": 1.0,
            "length_m": 120.0},
           {"mmsi": 247000002, "share": 0.25, "neighbours": [247000001], "nearest_m": 90.0, "sog_knots": 9.0,
            "length_m": 60.0})
    ms = int(pd.Timestamp("2016-02-03T10:00Z").value // 10**6)
    episode = Episode("messina", "high-any", "closed", ms, ms + 30 * 60_000, ms + 5 * 60_000, 9.0, 99.5, top)
    with open_store(settings) as store:
        store.write(pd.concat(frames, ignore_index=True), None, stats)
        store.record_alert_changes([episode], [], [], {})
    one = tmp / "messina"
    reports.write_report(reports.data_from_aggregates(settings, "messina", FEB), one)
    every = tmp / "all"
    reports_areas.write_comparison(reports_areas.areas_from_store(settings, FEB), FEB, every)
    return {"single": one / "report.html", "comparison": every / "report.html"}


def print_pdf(chromium: Path, page: Path, pdf: Path) -> None:
    run = subprocess.run(
        [str(chromium), *CHROMIUM_ARGS, "--no-pdf-header-footer", f"--print-to-pdf={pdf}", page.as_uri()],
        capture_output=True, text=True, timeout=120,
    )
    assert run.returncode == 0 and pdf.is_file() and pdf.stat().st_size > 0, run.stderr[-2000:]


def pdf_pages(pdf: Path) -> tuple[int, list[tuple[float, float]]]:
    info = subprocess.run(["pdfinfo", "-f", "1", "-l", "999", str(pdf)], capture_output=True, text=True, check=True)
    n = int(re.search(r"^Pages:\s+(\d+)", info.stdout, flags=re.M).group(1))
    sizes = [(float(w), float(h)) for w, h in re.findall(r"^Page\s+\d+ size:\s+([\d.]+) x ([\d.]+) pts", info.stdout, flags=re.M)]
    return n, sizes


def page_words(pdf: Path) -> list[list[tuple[str, float, float, float, float]]]:
    """Every page's words with their boxes (``pdftotext -bbox``): (word, xMin, yMin, xMax, yMax) in points."""
    out = subprocess.run(["pdftotext", "-bbox", str(pdf), "-"], capture_output=True, text=True, check=True).stdout
    pages: list[list[tuple[str, float, float, float, float]]] = []
    for chunk in re.findall(r"<page[^>]*>(.*?)</page>", out, flags=re.S):
        words = re.findall(r'<word xMin="([\d.]+)" yMin="([\d.]+)" xMax="([\d.]+)" yMax="([\d.]+)">(.*?)</word>', chunk)
        pages.append([(w, float(a), float(b), float(c), float(d)) for a, b, c, d, w in words])
    return pages


def assert_no_chart_split(page: str, words, n_charts: int) -> None:
    """Each chart's title (above it) and its caption (below it) are on one and the same page, far apart."""
    figures = re.findall(r"<figure id='chart-[^']+'><h3>(.*?)</h3>.*?<figcaption>(.*?) <a", page, flags=re.S)
    assert len(figures) == n_charts
    for title, caption in figures:
        on = page_of(words, " ".join(title.split()[:5]))
        below = page_of(words, " ".join(caption.split()[:6]))
        assert len(on) == 1 and on == below, (title, on, below)
        top = min(y0 for w, _, y0, _, _ in words[on[0] - 1] if w == title.split()[0])
        bottom = max(y1 for w, _, _, _, y1 in words[on[0] - 1] if w == caption.split()[0])
        assert bottom - top > 150, (title, top, bottom)   # the chart itself lies between them


def page_of(pages, phrase: str) -> list[int]:
    """Pages (1-based) whose text holds ``phrase`` (words joined by single spaces)."""
    return [i + 1 for i, words in enumerate(pages) if phrase in " ".join(w[0] for w in words)]


@pytest.mark.parametrize("which", ["single", "comparison"])
def test_printed_report_is_a4_with_no_chart_split_and_no_dark_background(chromium_path, poppler, pages, which, tmp_path):
    from PIL import Image

    html_path = pages[which]
    pdf = tmp_path / "report.pdf"
    print_pdf(chromium_path, html_path, pdf)
    n, sizes = pdf_pages(pdf)
    assert 2 <= n <= 12, n
    assert len(sizes) == n and all(abs(w - A4_PT[0]) < 2 and abs(h - A4_PT[1]) < 2 for w, h in sizes), sizes

    words = page_words(pdf)
    assert len(words) == n
    # every word inside its page (tables are not cut at the right edge)
    for i, ws in enumerate(words):
        assert all(x1 <= A4_PT[0] + 0.5 and x0 >= -0.5 for _, x0, _, x1, _ in ws), f"page {i + 1}"
    page = html_path.read_text()
    assert_no_chart_split(page, words, 3 if which == "single" else 1)
    # whatever the content above the charts, no chart is split: the same page with 35 to 210 mm more above them
    heading = "<h2>Charts</h2>" if which == "single" else "<h2>Chart</h2>"
    for extra_mm in (35, 70, 105, 140, 175, 210):
        variant = html_path.with_name(f"variant-{extra_mm}.html")
        variant.write_text(page.replace(heading, f"<div style='height:{extra_mm}mm'></div>{heading}"), encoding="utf-8")
        out = tmp_path / f"variant-{extra_mm}.pdf"
        print_pdf(chromium_path, variant, out)
        assert_no_chart_split(page, page_words(out), 3 if which == "single" else 1)

    # the rendered pages: as many as the PDF has, white backgrounds (dark pixels only in lines and text)
    prefix = tmp_path / "page"
    subprocess.run(["pdftoppm", "-r", "30", "-png", str(pdf), str(prefix)], check=True, capture_output=True, timeout=120)
    images = sorted(tmp_path.glob("page*.png"))
    assert len(images) == n
    for img in images:
        grey = np.asarray(Image.open(img).convert("L"), dtype=np.float64)
        assert grey.mean() > 200 and (grey < 80).mean() < 0.08, (img.name, grey.mean(), (grey < 80).mean())
        h, w = (d - d % 8 for d in grey.shape)
        blocks = grey[:h, :w].reshape(h // 8, 8, w // 8, 8).mean(axis=(1, 3))
        assert blocks.min() > 60, img.name   # no dark area of 7 mm x 7 mm anywhere (a dark background would be)


@pytest.fixture(scope="module")
def browser(chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(chromium_path), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@pytest.mark.parametrize("which", ["single", "comparison"])
def test_on_a_phone_tables_scroll_in_their_box_and_charts_fit(browser, pages, which):
    page = browser.new_page(viewport={"width": 390, "height": 844})
    try:
        page.goto(pages[which].as_uri())
        width = page.evaluate("window.innerWidth")
        assert width == 390
        assert page.evaluate("document.documentElement.scrollWidth") <= width
        boxes = page.evaluate(
            "[...document.querySelectorAll('.scroll')].map(b => ({client: b.clientWidth, scroll: b.scrollWidth,"
            " right: b.getBoundingClientRect().right, overflow: getComputedStyle(b).overflowX}))"
        )
        assert boxes and all(b["right"] <= width + 0.5 and b["overflow"] == "auto" for b in boxes)
        assert any(b["scroll"] > b["client"] for b in boxes), "no table is wider than the phone: nothing to check"
        charts = page.evaluate(
            "[...document.querySelectorAll('figure svg')].map(s => { const r = s.getBoundingClientRect();"
            " return {left: r.left, right: r.right, width: r.width, height: r.height,"
            " body: document.body.clientWidth}; })"
        )
        assert len(charts) == (3 if which == "single" else 1)
        for c in charts:
            assert c["left"] >= 0 and c["right"] <= width + 0.5
            assert c["width"] >= 0.9 * (c["body"] - 32)   # the body's width less its padding
            assert c["height"] > 0.2 * c["width"]          # scaled, not squashed
    finally:
        page.close()
