"""Helpers for the API tests: the one error-shape check, filled SQLite stores, pandas references.

* :func:`assert_api_error` is the single check of the error shape; every
  error test goes through it.
* :func:`simulated_minutes` / :func:`simulated_ships` make per-minute and
  per-ship rows; :func:`fill_store` writes them to a real SQLite file with
  SQLAlchemy Core, computing ``local_month``/``local_date``/``local_hour``
  with :mod:`zoneinfo` (independently of the store's own code).
* :class:`Held` and :func:`until_set` hold a computation in a worker thread
  while a test looks at what the other callers get meanwhile;
* ``pandas_monthly`` / ``pandas_hourly`` / ``pandas_daily`` restate
  docs/method.md §8 in pandas from the UTC minute and the area's time zone;
  :func:`compare_aggregates` checks :mod:`service.aggregates` against them
  on any store (a URL and an area), simulated or filled by the pipeline.
"""

from __future__ import annotations

import asyncio
import math
import threading
import warnings
from collections.abc import Iterable
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import sqlalchemy as sa

from service.store import schema, summary
from service.store.schema import EDITS_KEY
from service.store.sql import WRITES_KEY

with warnings.catch_warnings():
    # starlette's TestClient prefers httpx2 and warns when it runs on httpx (still supported)
    warnings.filterwarnings("ignore", message=r"Using `httpx` with `starlette.testclient` is deprecated")
    from starlette.testclient import TestClient

__all__ = ["Served", "TestClient", "assert_api_error", "compare_aggregates", "fill_store"]

ERROR_KEYS = {"status", "code", "message", "details"}


def assert_api_error(response: Any, status: int, code: str | None = None) -> dict[str, Any]:
    """The response is an error of the one shape, with this status (and code); returns the body."""
    assert response.status_code == status, (response.status_code, response.text[:500])
    assert response.headers["content-type"].startswith("application/json"), response.headers["content-type"]
    body = response.json()
    assert set(body) == ERROR_KEYS, body
    assert body["status"] == status
    assert isinstance(body["code"], str) and body["code"]
    assert isinstance(body["message"], str) and body["message"]
    assert isinstance(body["details"], dict)
    assert "Traceback" not in response.text and 'File "' not in response.text
    if code is not None:
        assert body["code"] == code, body
    if status == 401:
        assert response.headers.get("www-authenticate") == "Bearer"
    return body


# --------------------------------------------------------------------------- simulated rows


def simulated_minutes(
    area: str,
    start: datetime,
    end: datetime,
    *,
    seed: int = 5,
    keep_fraction: float = 0.9,
    zero_fraction: float = 0.03,
    coord_mode: str = "degrees",
) -> pd.DataFrame:
    """Per-minute rows over ``[start, end)``: some minutes missing, some with DECI 0.

    DECI follows a daily cycle times log-normal noise, so hour-of-day means differ.
    """
    rng = np.random.default_rng(seed)
    all_minutes = pd.date_range(start, end, freq="60s", inclusive="left", tz="UTC")
    keep = rng.random(len(all_minutes)) < keep_fraction
    minute = all_minutes[keep]
    n = len(minute)
    hour = minute.hour.to_numpy()
    deci = np.exp(rng.normal(-2.0 + 0.6 * np.sin(2 * np.pi * hour / 24.0), 0.5, n))
    deci[rng.random(n) < zero_fraction] = 0.0
    ln_deci = np.where(deci > 0, np.log(np.where(deci > 0, deci, 1.0)), 0.0)
    n_ships = rng.integers(1, 41, n)
    n_moving = (n_ships * rng.random(n)).astype(np.int64)
    return pd.DataFrame(
        {
            "area": area,
            "minute": minute,
            "deci": deci,
            "ln_deci": ln_deci,
            "n_ships": n_ships.astype(np.int64),
            "n_moving": n_moving,
            "n_no_length": (n_ships - n_moving) // 2,
            "n_no_interval": (n_ships - n_moving) // 3,
            "coord_mode": coord_mode,
        }
    )


def simulated_ships(area: str, minute: datetime, n: int, *, seed: int = 9) -> pd.DataFrame:
    """Per-ship rows of one minute (one unknown speed, one unknown length)."""
    rng = np.random.default_rng(seed)
    lon = 15.6 + rng.random(n) * 0.1
    lat = 38.1 + rng.random(n) * 0.1
    sog = rng.random(n) * 20
    sog[0] = np.nan
    length = rng.integers(20, 300, n).astype(float)
    length[-1] = np.nan
    return pd.DataFrame(
        {
            "area": area,
            "minute": pd.Timestamp(minute).tz_convert("UTC") if pd.Timestamp(minute).tzinfo else
            pd.Timestamp(minute, tz="UTC"),
            "mmsi": 200_000_000 + np.arange(n, dtype=np.int64) * 7,
            "lon": lon,
            "lat": lat,
            "x_deg": lon,
            "y_deg": lat,
            "sog_knots": sog,
            "ship_class": ["A"] * (n - 1) + ["B"],
            "length_m": length,
            "interval_s": np.full(n, 10.0),
            "d_min_deg": rng.random(n) * 0.01,
            "radius_deg": np.where(np.isnan(sog) | np.isnan(length), 0.0, rng.random(n) * 0.02),
            "k": rng.integers(1, 6, n).astype(np.int64),
            "entropy": rng.random(n),
            "deci": rng.random(n) * 3,
        }
    )


# --------------------------------------------------------------------------- writing a store


def local_columns(minutes: Iterable[datetime], tz: str) -> tuple[list[str], list[str], list[int]]:
    """``local_month``, ``local_date``, ``local_hour`` of UTC minutes, by :mod:`zoneinfo`."""
    zone = ZoneInfo(tz)
    months, dates, hours = [], [], []
    for m in minutes:
        local = m.astimezone(zone)
        months.append(f"{local.year:04d}-{local.month:02d}")
        dates.append(f"{local.year:04d}-{local.month:02d}-{local.day:02d}")
        hours.append(local.hour)
    return months, dates, hours


def _py(value: Any) -> Any:
    if isinstance(value, (np.floating, float)):
        return None if math.isnan(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, pd.Timestamp):
        return value.to_pydatetime()
    return value


def create_store(database_url: str) -> sa.Engine:
    engine = sa.create_engine(database_url)
    schema.metadata.create_all(engine)
    return engine


def bump_writes(conn: sa.Connection, key: str = WRITES_KEY) -> None:
    """Count a write in ``deci_meta.writes`` (or the counter ``key``), as ``Store.write`` does in its
    transaction."""
    updated = conn.execute(
        schema.meta.update().where(schema.meta.c.key == key)
        .values(value=sa.cast(sa.cast(schema.meta.c.value, sa.BigInteger) + 1, sa.Text))
    ).rowcount
    if not updated:
        conn.execute(schema.meta.insert().values(key=key, value="1"))


def _before_newest(conn: sa.Connection, written: pd.DataFrame) -> bool:
    """Whether ``written`` holds a minute at or before its area's newest stored one (a write that
    ``Store.write`` counts in ``deci_meta.edits``)."""
    c = schema.minutes.c
    for area, part in written.groupby("area"):
        newest = conn.execute(sa.select(sa.func.max(c.minute)).where(c.area == str(area))).scalar()
        if newest is not None and part["minute"].min() <= pd.Timestamp(newest).tz_localize(None).tz_localize("UTC"):
            return True
    return False


def insert_minutes(engine: sa.Engine, frame: pd.DataFrame, timezones: dict[str, str]) -> None:
    """Append per-minute rows (SQLAlchemy Core), with local columns from :func:`local_columns` and their
    hour summary (``hour_stats``, :mod:`service.store.summary`),
    counted as a store write."""
    if frame.empty:
        return
    rows = []
    for area, part in frame.groupby("area", sort=False):
        minutes = [t.to_pydatetime() for t in part["minute"]]
        months, dates, hours = local_columns(minutes, timezones[str(area)])
        for i, rec in enumerate(part.to_dict("records")):
            rec = {k: _py(v) for k, v in rec.items()}
            rec.update(local_month=months[i], local_date=dates[i], local_hour=hours[i])
            rows.append(rec)
    written = pd.DataFrame(rows)
    written["minute"] = pd.to_datetime(written["minute"], utc=True)
    with engine.begin() as conn:
        hours = summary.plan(conn, written)  # the hour summary, kept as Store.write keeps it
        edits = _before_newest(conn, written)
        conn.execute(schema.minutes.insert(), rows)
        summary.apply(conn, hours)
        if edits:
            bump_writes(conn, EDITS_KEY)
        bump_writes(conn)


def insert_ships(engine: sa.Engine, frame: pd.DataFrame) -> None:
    rows = [{k: _py(v) for k, v in rec.items()} for rec in frame.to_dict("records")]
    with engine.begin() as conn:
        conn.execute(schema.ships.insert(), rows)
        bump_writes(conn)


def fill_store(
    database_url: str,
    minutes: pd.DataFrame,
    timezones: dict[str, str],
    ships: pd.DataFrame | None = None,
) -> sa.Engine:
    """A new store at ``database_url`` holding these rows; the caller disposes the engine."""
    engine = create_store(database_url)
    insert_minutes(engine, minutes, timezones)
    if ships is not None:
        insert_ships(engine, ships)
    return engine


# --------------------------------------------------------------------------- pandas references (docs/method.md §8)


def _local(frame: pd.DataFrame, tz: str) -> pd.DataFrame:
    out = frame.copy()
    local = pd.to_datetime(out["minute"], utc=True).dt.tz_convert(tz)
    out["month"] = local.dt.strftime("%Y-%m")
    out["date"] = local.dt.strftime("%Y-%m-%d")
    out["hour"] = local.dt.hour
    return out


def _ln0(x: float) -> float:
    return math.log(x) if x > 0 else 0.0


def pandas_monthly(frame: pd.DataFrame, tz: str, scale: str = "log") -> pd.DataFrame:
    """Table 10 from the per-minute rows: month, max, min, mean, minutes."""
    f = _local(frame, tz)
    g = f.groupby("month")
    if scale == "log":
        out = g["ln_deci"].agg(["max", "min", "mean", "count"])
    else:
        out = g["deci"].agg(["max", "min", "mean", "count"])
        for col in ("max", "min", "mean"):
            out[col] = out[col].map(_ln0)
    return out.rename(columns={"count": "minutes"}).reset_index()


def pandas_hourly(frame: pd.DataFrame, tz: str, scale: str = "log") -> pd.DataFrame:
    """Figure 20: month, hour, mean, minutes."""
    f = _local(frame, tz)
    col = "ln_deci" if scale == "log" else "deci"
    out = f.groupby(["month", "hour"])[col].agg(["mean", "count"]).rename(columns={"count": "minutes"})
    if scale != "log":
        out["mean"] = out["mean"].map(_ln0)
    return out.reset_index()


def pandas_daily(frame: pd.DataFrame, tz: str, date: str) -> pd.DataFrame:
    """Figure 22: for each local hour of ``date``, the first minute's ln_deci and n_ships."""
    f = _local(frame, tz)
    day = f[f["date"] == date].sort_values("minute")
    first = day.groupby("hour", as_index=False).first()
    return first[["hour", "minute", "ln_deci", "n_ships"]].reset_index(drop=True)


def read_minutes_frame(engine: sa.Engine, area: str) -> pd.DataFrame:
    """Every stored minute of ``area`` (plain Core select), minute as UTC Timestamps."""
    c = schema.minutes.c
    with engine.connect() as conn:
        rows = conn.execute(
            sa.select(c.minute, c.deci, c.ln_deci, c.n_ships, c.n_moving).where(c.area == area).order_by(c.minute)
        ).all()
    frame = pd.DataFrame(rows, columns=["minute", "deci", "ln_deci", "n_ships", "n_moving"])
    frame["minute"] = pd.to_datetime(frame["minute"], utc=True)
    return frame


def compare_aggregates(database_url: str, area: str, tz: str, *, dates: int = 3, rel: float = 1e-9) -> int:
    """Check :mod:`service.aggregates` against the pandas references on a store; returns minutes compared.

    Works on any store (a simulated one, or one the pipeline filled from real
    data): monthly and hourly on both scales, and ``dates`` local dates of daily.
    """
    from service import aggregates

    engine = sa.create_engine(database_url)
    try:
        frame = read_minutes_frame(engine, area)
        with engine.connect() as conn:
            for scale in ("log", "linear"):
                got = [m.as_dict() for m in aggregates.monthly(conn, area, scale=scale)]
                want = pandas_monthly(frame, tz, scale).to_dict("records")
                assert [g["month"] for g in got] == [w["month"] for w in want]
                for g, w in zip(got, want, strict=True):
                    assert g["minutes"] == w["minutes"]
                    for key in ("max", "min", "mean"):
                        assert math.isclose(g[key], w[key], rel_tol=rel, abs_tol=1e-12), (scale, g, w)
                got_h = [h.as_dict() for h in aggregates.hourly(conn, area, scale=scale)]
                want_h = pandas_hourly(frame, tz, scale).to_dict("records")
                assert [(g["month"], g["hour"], g["minutes"]) for g in got_h] == [
                    (w["month"], int(w["hour"]), w["minutes"]) for w in want_h
                ]
                for g, w in zip(got_h, want_h, strict=True):
                    assert math.isclose(g["mean"], w["mean"], rel_tol=rel, abs_tol=1e-12), (scale, g, w)
            local_dates = sorted(set(_local(frame, tz)["date"]))
            for day in local_dates[:: max(1, len(local_dates) // max(dates, 1))][:dates]:
                got_d = [p.as_dict() for p in aggregates.daily(conn, area, day)]
                want_d = pandas_daily(frame, tz, day).to_dict("records")
                assert [(g["hour"], pd.Timestamp(g["minute"])) for g in got_d] == [
                    (int(w["hour"]), w["minute"]) for w in want_d
                ]
                for g, w in zip(got_d, want_d, strict=True):
                    assert g["ln_deci"] == w["ln_deci"] and g["n_ships"] == w["n_ships"]
        return len(frame)
    finally:
        engine.dispose()


def month_start(year: int, month: int, tz: str = "UTC") -> datetime:
    return datetime(year, month, 1, tzinfo=ZoneInfo(tz)).astimezone(UTC)


def utc_minutes(start: datetime, n: int) -> list[datetime]:
    return [start + timedelta(minutes=i) for i in range(n)]


# --------------------------------------------------------------------------- a real server


def wait_healthy(base: str, proc: Any, *, timeout_s: float, output: Any = None) -> None:
    """Poll ``base/healthz`` until it answers 200; fail if the server process ``proc`` ends or time runs out.

    ``output()`` (optional) gives the server's output for the failure message.
    """
    import subprocess
    import time

    import httpx

    assert isinstance(proc, subprocess.Popen)
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, output() if output is not None else f"server exited with {proc.returncode}"
        try:
            if httpx.get(base + "/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"{base} did not answer /healthz within {timeout_s:g} s"
        time.sleep(0.1)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Served:
    """An app under real uvicorn in a thread, on a free loopback port (``with Served(app) as s: s.url(...)``)."""

    def __init__(self, app: Any, *, timeout_s: float = 20.0, **config: Any) -> None:
        import threading

        import uvicorn

        from service.commands.serve import _make_server_class

        self.port = free_port()
        self.timeout_s = timeout_s
        options = {"lifespan": "on", "log_level": "warning", "timeout_graceful_shutdown": 2, **config}
        cfg = uvicorn.Config(app, host="127.0.0.1", port=self.port, **options)
        self.server = _make_server_class()(cfg, stop_feed=app.state.deci.hub.stop_threadsafe)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def url(self, path: str) -> str:
        return self.base + path

    def __enter__(self) -> Served:
        import time

        self.thread.start()
        deadline = time.monotonic() + self.timeout_s
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.thread.is_alive():
            self.server.handle_exit(2, None)
            self.thread.join(self.timeout_s)
        assert not self.thread.is_alive(), "uvicorn did not stop"


# --------------------------------------------------------------------------- held computations


class Held:
    """A function a test lets return: sets ``entered`` when called, waits for ``release``, then returns
    ``value`` (by default its call number; ``calls`` counts them), or raises when ``fail`` is set."""

    def __init__(self, value: Any = None) -> None:
        self.value = value
        self.calls = 0
        self.entered = threading.Event()
        self.release = threading.Event()
        self.fail = False

    def __call__(self) -> Any:
        self.calls += 1
        n = self.calls
        self.entered.set()
        assert self.release.wait(10)
        if self.fail:
            raise RuntimeError(f"call {n} failed")
        return n if self.value is None else self.value


async def until_set(event: threading.Event) -> None:
    """Wait (on the event loop, at most 5 s) until ``event`` is set: a held computation has started."""
    for _ in range(1000):
        if event.is_set():
            return
        await asyncio.sleep(0.005)
    raise AssertionError("the computation did not start")
