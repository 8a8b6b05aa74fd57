"""A snapshot's body goes gzip-compressed to clients that accept it: compressed once, the same JSON.

A real store (a 300-ship minute whose radii span the area: each ship lists
nearly every other as a neighbour, the O(n^2) body that the compression is
for, and a 6-ship minute under the size threshold) behind a real uvicorn
server on loopback, read with raw HTTP/1.1 so that what the server sent is
seen as it was sent (an HTTP library would undo the encoding).
"""

from __future__ import annotations

import gzip
import json
import socket

import numpy as np
import pandas as pd
import pytest

from service.api.app import create_app
from service.api.encoding import GZIP_MIN_BYTES, accepts_gzip
from service.compute import compute_minutes
from service.settings import load_settings
from service.store import Store
from tests.api_helpers import Served
from tests.config_files import MESSINA_BBOX

BIG = pd.Timestamp("2026-03-01T12:00:00Z")
SMALL = pd.Timestamp("2026-03-01T12:01:00Z")


def _snapshot(minute: pd.Timestamp, n: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    lon = 15.50 + rng.random(n) * 0.2
    lat = 38.00 + rng.random(n) * 0.3
    return pd.DataFrame({
        "area": "messina", "minute": minute, "mmsi": 247_000_000 + np.arange(n, dtype=np.int64) * 7,
        "lon": lon, "lat": lat, "x_deg": lon, "y_deg": lat, "sog_knots": 1.0 + rng.random(n) * 14,
        "ship_class": "A", "length_m": rng.integers(20, 300, n).astype(float), "interval_s": 10.0,
        "d_min_deg": 0.001, "radius_deg": 0.3 + rng.random(n) * 0.2,
    })


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    folder = tmp_path_factory.mktemp("encoding")
    url = f"sqlite:///{folder / 'deci.sqlite'}"
    with Store.open(data_dir=folder, database_url=url, area_timezones={"messina": "Europe/Rome"}) as store:
        for minute, n in ((BIG, 300), (SMALL, 6)):
            store.write(*compute_minutes(_snapshot(minute, n, seed=n), {"messina": "degrees"}))
    settings = load_settings().with_overrides(
        store={"database_url": url, "data_dir": str(folder)},
        areas=[{"name": "messina", "bbox": MESSINA_BBOX, "timezone": "Europe/Rome"}],
    )
    with Served(create_app(settings)) as s:
        yield s


def raw_get(port: int, path: str, accept_encoding: str | None, method: str = "GET") -> tuple[int, dict, bytes]:
    """One request on a new connection: ``(status, headers lower-cased, body bytes as sent)``."""
    head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n"
    if accept_encoding is not None:
        head += f"Accept-Encoding: {accept_encoding}\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=20) as sock:
        sock.sendall((head + "\r\n").encode())
        data = b""
        while chunk := sock.recv(1 << 16):
            data += chunk
    top, _, body = data.partition(b"\r\n\r\n")
    lines = top.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    if method != "HEAD":
        assert int(headers["content-length"]) == len(body)
    return int(lines[0].split()[1]), headers, body


def path(minute: pd.Timestamp) -> str:
    return f"/api/v1/areas/messina/minutes/{minute.strftime('%Y-%m-%dT%H:%M:%SZ')}"


def test_a_large_snapshot_is_gzip_for_a_client_that_accepts_it(served):
    status, plain_headers, plain = raw_get(served.port, path(BIG), None)
    assert status == 200 and "content-encoding" not in plain_headers
    assert plain_headers["vary"] == "Accept-Encoding"
    doc = json.loads(plain)
    assert len(doc["ships"]["features"]) == 300
    # the body the compression is for: nearly every ship lists nearly every other
    assert np.median([len(f["properties"]["neighbours"]) for f in doc["ships"]["features"]]) > 250
    assert len(plain) >= GZIP_MIN_BYTES
    for accept in ("gzip", "gzip, deflate, br, zstd", "br;q=1.0, gzip;q=0.8", "*", "GZIP"):
        status, headers, zipped = raw_get(served.port, path(BIG), accept)
        assert status == 200 and headers["content-encoding"] == "gzip", accept
        assert headers["vary"] == "Accept-Encoding" and headers["content-type"] == "application/json"
        assert gzip.decompress(zipped) == plain
        assert len(zipped) * 10 < len(plain)


def test_a_client_that_refuses_gzip_or_a_small_body_gets_it_as_it_is(served):
    _, _, plain = raw_get(served.port, path(BIG), None)
    for accept in ("identity", "gzip;q=0", "br, deflate", "*;q=0", "gzip;q=x", ""):
        status, headers, body = raw_get(served.port, path(BIG), accept)
        assert status == 200 and "content-encoding" not in headers, accept
        assert body == plain
    status, headers, small = raw_get(served.port, path(SMALL), "gzip")
    assert status == 200 and "content-encoding" not in headers
    assert len(small) < GZIP_MIN_BYTES and len(json.loads(small)["ships"]["features"]) == 6


def test_head_names_the_encoding_without_a_body(served):
    status, headers, body = raw_get(served.port, path(BIG), "gzip", method="HEAD")
    _, _, zipped = raw_get(served.port, path(BIG), "gzip")
    assert status == 200 and headers["content-encoding"] == "gzip" and body == b""
    assert int(headers["content-length"]) == len(zipped)


def test_an_unknown_minute_is_the_usual_error_whatever_the_encoding(served):
    status, headers, body = raw_get(served.port, path(pd.Timestamp("2026-03-01T13:00:00Z")), "gzip")
    assert status == 404 and "content-encoding" not in headers
    assert json.loads(body)["code"]


@pytest.mark.parametrize(("value", "expected"), [
    ("gzip", True), ("x-gzip", True), ("deflate, gzip;q=0.001", True), (" gzip ; q=1 ", True),
    ("gzip;q=0", False), ("gzip;q=0.0", False), ("*", True), ("*;q=0", False), ("br, *;q=0.1", True),
    ("gzip;q=0, *", False), ("identity", False), ("", False), (None, False), ("gzip;q=oops", False),
])
def test_accept_encoding_values(value, expected):
    assert accepts_gzip(value) is expected
