"""Store write throughput: a year of minute rows, a day and a month of ship rows; aggregates while written.

For each, the rows/s of the store's SQLite upsert and Parquet day-file writes,
and the ratio against a baseline measured in the same run on the same data:
plain ``sqlite3`` ``executemany`` of an ``INSERT`` into a bare table (no key,
no upsert, values already Python tuples), and one ``pyarrow.parquet.write_table``
of the whole table. Also the rewrite of the same rows (the upsert/merge path)
and the read-back of the year.

Aggregates while the store is written: a year of minutes stored, a writer
thread storing one new minute every 20 ms (each write invalidates the API's
result cache, so every ``/monthly``, ``/hourly`` or ``/daily`` request after it
computes anew), and the same queries timed from the hour summary
(``source="summary"``, what the API reads) and recomputed from the minutes
(``source="minutes"``, what it read before), interleaved in the same run; the
ratio is recompute / summary. Also the cost of a one-minute write with and
without keeping the summary.

``python -m tests.benchmarks store``; ``DECI_BENCH_QUICK=1`` runs a tenth of
the sizes (two months of minutes for the aggregates).
"""

from __future__ import annotations

import math
import os
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from service import aggregates
from service.store import Store
from service.store import sql as sql_module
from service.store.parquet import MINUTES_SCHEMA, PART_LEVELS, SHIPS_SCHEMA, ParquetStore
from service.store.read import Reader

SHIPS_PER_MINUTE = 30  # ~16 million ship rows a year
LIVE_SHIPS = 175
"""Ships per minute of the day written minute by minute (the live benchmark's strait at its busiest)."""
START = pd.Timestamp("2018-01-01", tz="UTC")


def _minutes(n: int, rng: np.random.Generator) -> pd.DataFrame:
    deci = rng.uniform(0.01, 50, n)
    n_ships = rng.integers(1, 60, n)
    return pd.DataFrame(
        {
            "area": "messina",
            "minute": START + pd.to_timedelta(np.arange(n), unit="min"),
            "deci": deci,
            "ln_deci": np.log(deci),
            "n_ships": n_ships,
            "n_moving": n_ships // 2,
            "n_no_length": 0,
            "n_no_interval": 0,
            "coord_mode": "degrees",
        }
    )


def _ships(n_minutes: int, rng: np.random.Generator, per_minute: int = SHIPS_PER_MINUTE) -> pd.DataFrame:
    n = n_minutes * per_minute
    minute = START + pd.to_timedelta(np.repeat(np.arange(n_minutes), per_minute), unit="min")
    sog = rng.uniform(0, 25, n)
    sog[::9] = np.nan
    return pd.DataFrame(
        {
            "area": "messina",
            "minute": minute,
            "mmsi": np.tile(np.arange(per_minute, dtype=np.int64) + 247_000_000, n_minutes),
            "lon": rng.uniform(15.45, 15.8, n),
            "lat": rng.uniform(37.9, 38.35, n),
            "x_deg": rng.uniform(15.45, 15.8, n),
            "y_deg": rng.uniform(37.9, 38.35, n),
            "sog_knots": sog,
            "ship_class": np.where(np.arange(n) % 4 == 0, "B", "A").astype(object),
            "length_m": rng.uniform(10, 300, n),
            "interval_s": rng.uniform(2, 30, n),
            "d_min_deg": rng.uniform(0, 0.01, n),
            "radius_deg": rng.uniform(0, 0.01, n),
            "k": rng.integers(1, 20, n),
            "entropy": rng.uniform(0, 5, n),
            "deci": rng.uniform(0, 1e5, n),
        }
    )


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _baseline_sqlite(path: Path, table: str, frame: pd.DataFrame) -> float:
    """Plain sqlite3: bare table, one transaction, executemany of ready tuples (WAL, synchronous=NORMAL)."""
    rows = list(
        zip(
            *(
                frame[c].astype(str).tolist() if frame[c].dtype.kind == "M" else frame[c].tolist()
                for c in frame.columns
            ),
            strict=True,
        )
    )
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    conn.execute(f"CREATE TABLE {table} ({', '.join(frame.columns)})")
    sql = f"INSERT INTO {table} VALUES ({', '.join('?' * len(frame.columns))})"

    def run() -> None:
        conn.execute("BEGIN")
        conn.executemany(sql, rows)
        conn.execute("COMMIT")

    elapsed = _timed(run)
    conn.close()
    return elapsed


def _baseline_parquet(path: Path, frame: pd.DataFrame, schema: pa.Schema) -> float:
    table = pa.Table.from_pandas(frame[list(schema.names)], schema=schema, preserve_index=False)
    return _timed(lambda: pq.write_table(table, path, compression="zstd"))


def _case(label: str, kind: str, frame: pd.DataFrame, tmp: Path) -> None:
    """Time the store's SQL and Parquet writes of ``frame`` (a ``kind`` table) and their baselines."""
    n = len(frame)
    with Store.open(
        data_dir=tmp / label,
        database_url=f"sqlite:///{tmp / label}/deci.sqlite",
        area_timezones={"messina": "Europe/Rome"},
    ) as store:
        if kind == "minutes":
            rows = store._prepare_minutes(frame)
            schema = MINUTES_SCHEMA
        else:
            rows = frame
            schema = SHIPS_SCHEMA
        store.sql.validate({kind: rows})
        sql_s = _timed(lambda: store.sql.write({kind: rows}))
        sql_again_s = _timed(lambda: store.sql.write({kind: rows}))
        pq_s = _timed(lambda: store.parquet.write(kind, rows))
        pq_again_s = _timed(lambda: store.parquet.write(kind, rows))
        read_sql_s = _timed(
            lambda: (
                store.read_minutes("messina")
                if kind == "minutes"
                else store.read_ships("messina", start=START)
            )
        )
        read_pq_s = _timed(
            lambda: (
                store.read_minutes("messina", source="parquet")
                if kind == "minutes"
                else store.read_ships("messina", start=START, source="parquet")
            )
        )
    base_sql_s = _baseline_sqlite(tmp / f"{label}-baseline.sqlite", kind, rows)
    base_pq_s = _baseline_parquet(tmp / f"{label}-baseline.parquet", rows, schema)
    print(f"-- {label}: {n:,} {kind} rows")
    for name, secs, base in (
        ("SQLite upsert, new rows    ", sql_s, base_sql_s),
        ("SQLite upsert, same rows   ", sql_again_s, base_sql_s),
        ("Parquet day files, new     ", pq_s, base_pq_s),
        ("Parquet day files, merge   ", pq_again_s, base_pq_s),
    ):
        print(
            f"   {name} {n / secs:>12,.0f} rows/s  ({secs:6.2f} s)  x{base / secs:5.2f} of baseline"
        )
    print(f"   baseline sqlite3 executemany {n / base_sql_s:>11,.0f} rows/s  ({base_sql_s:6.2f} s)")
    print(f"   baseline pq.write_table      {n / base_pq_s:>11,.0f} rows/s  ({base_pq_s:6.2f} s)")
    print(
        f"   read back: SQL {n / read_sql_s:,.0f} rows/s, Parquet {n / read_pq_s:,.0f} rows/s",
        flush=True,
    )


def _day_by_minute(tmp: Path, minutes: int, rng: np.random.Generator) -> None:
    """A day of ships written one minute at a time (the live worker's writes) to Parquet: each write's
    time, with the parts folded straight into the day file (``part_levels=1``, as before) and merged in
    levels first (the default), on the same rows."""
    frame = _ships(minutes, rng, per_minute=LIVE_SHIPS)
    bounds = np.flatnonzero(np.diff(pd.DatetimeIndex(frame["minute"]).asi8)) + 1
    pieces = np.split(np.arange(len(frame)), bounds)
    print(f"-- a day written minute by minute: {minutes:,} writes of {LIVE_SHIPS} ships to Parquet")
    for label, levels in (("parts folded into the day file every 16 writes", 1),
                          (f"parts merged in levels ({PART_LEVELS}), the day file every 256 writes", PART_LEVELS)):
        store = ParquetStore(tmp / f"parts-{levels}", part_levels=levels)
        times = []
        for rows in pieces:
            t0 = time.perf_counter()
            store.write("ships", frame.iloc[rows])
            times.append(time.perf_counter() - t0)
        last = times[-len(times) // 6:]  # the last sixth of the day, the day file at its largest
        print(f"   {label}: {sum(times):.1f} s; per write p50 {_percentile_ms(times, 50):.1f} ms, "
              f"p99 {_percentile_ms(times, 99):.1f} ms, max {max(times) * 1000:.0f} ms; last sixth of the day "
              f"p99 {_percentile_ms(last, 99):.1f} ms", flush=True)


def _percentile_ms(times_s: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(times_s) * 1000, q))


def _aggregates_while_written(tmp: Path, n_minutes: int, rounds: int, rng: np.random.Generator) -> None:
    """/monthly, /hourly and /daily computations from the summary and from the minutes, under writes."""
    url = f"sqlite:///{tmp}/aggregates/deci.sqlite"
    frame = _minutes(n_minutes, rng)
    with Store.open(data_dir=tmp / "aggregates", database_url=url, area_timezones={"messina": "Europe/Rome"}) as store:
        month = 30 * 1440
        for lo in range(0, n_minutes, month):
            store.sql.write({"minutes": store._prepare_minutes(frame.iloc[lo:lo + month])})
        later = _minutes(n_minutes + 200_000, rng).iloc[n_minutes:].reset_index(drop=True)
        one = [store._prepare_minutes(later.iloc[i:i + 1]) for i in range(3000)]
        _one_minute_writes(tmp, frame.iloc[:month], later.iloc[:600])

        stop = threading.Event()
        written = [0]

        def writer() -> None:
            for f in one:
                if stop.is_set():
                    return
                store.sql.write({"minutes": f})
                written[0] += 1
                time.sleep(0.02)

        last = frame["minute"].iloc[-1].tz_convert("Europe/Rome")
        d1 = last.strftime("%Y-%m-%d")
        d0 = (last - pd.Timedelta(days=30)).strftime("%Y-%m-%d")
        queries: dict[str, Callable[[Reader, str], object]] = {
            "/monthly (all months)": lambda r, src: _with_conn(
                r, lambda c: aggregates.monthly(c, "messina", source=src)),
            "/hourly (all months)": lambda r, src: _with_conn(
                r, lambda c: aggregates.hourly(c, "messina", source=src)),
            "/daily (31 days, first)": lambda r, src: _with_conn(
                r, lambda c: aggregates.daily_range(c, "messina", d0, d1, "first", source=src)),
        }
        reader = Reader.open(url)
        times: dict[tuple[str, str], list[float]] = {(q, s): [] for q in queries for s in aggregates.SOURCES}
        for run in queries.values():  # warm: the first read of each table fills the page cache
            for src in aggregates.SOURCES:
                run(reader, src)
        thread = threading.Thread(target=writer, daemon=True)
        started = time.perf_counter()
        thread.start()
        try:
            for _ in range(rounds):
                for name, run in queries.items():
                    for src in aggregates.SOURCES:
                        times[(name, src)].append(_timed(lambda run=run, src=src: run(reader, src)))
        finally:
            stop.set()
            thread.join()
            elapsed = time.perf_counter() - started
        same = _summary_equals_recomputation(reader)
        reader.close()
    print(f"-- aggregates while written: {n_minutes:,} minutes stored, {written[0]} one-minute writes in "
          f"{elapsed:.1f} s meanwhile, {rounds} rounds; summary equals recomputation: {same}")
    for name in queries:
        old, new = times[(name, "minutes")], times[(name, "summary")]
        print(f"   {name:25} recompute p50 {_percentile_ms(old, 50):7.1f} ms p99 {_percentile_ms(old, 99):7.1f} ms"
              f" | summary p50 {_percentile_ms(new, 50):6.2f} ms p99 {_percentile_ms(new, 99):6.2f} ms"
              f" | x{_percentile_ms(old, 50) / _percentile_ms(new, 50):6.1f} (p50)"
              f" x{_percentile_ms(old, 99) / _percentile_ms(new, 99):6.1f} (p99)", flush=True)


def _one_minute_writes(tmp: Path, month: pd.DataFrame, later: pd.DataFrame) -> None:
    """A one-minute write (the live worker's) keeping the hour summary, and without it (its two calls
    skipped: a separate store, whose summary is then left behind), after a month of minutes."""
    url = f"sqlite:///{tmp}/one-minute/deci.sqlite"
    with Store.open(data_dir=tmp / "one-minute", database_url=url, area_timezones={"messina": "Europe/Rome"}) as st:
        st.sql.write({"minutes": st._prepare_minutes(month)})
        frames = [st._prepare_minutes(later.iloc[i:i + 1]) for i in range(len(later))]

        def writes(part: list[pd.DataFrame]) -> float:
            return _timed(lambda: [st.sql.write({"minutes": f}) for f in part]) / len(part)

        third = len(frames) // 3
        with_s = writes(frames[:third])
        real_plan = sql_module.summary.plan
        sql_module.summary.plan = lambda conn, f: None  # type: ignore[assignment,return-value]
        try:
            without_s = writes(frames[third:2 * third])
        finally:
            sql_module.summary.plan = real_plan
        with_again_s = writes(frames[2 * third:])
    with_ms = 1000 * min(with_s, with_again_s)  # the two halves around the baseline: the steadier one
    print(f"-- one-minute write, SQLite: {with_ms:.2f} ms keeping the hour summary, {1000 * without_s:.2f} ms "
          f"without it (x{with_ms / (1000 * without_s):.2f})")


def _summary_equals_recomputation(reader: Reader) -> bool:
    """Monthly and hourly on both scales: the same cells and counts, means to 1e-12, extremes exact."""
    with reader.connect() as conn:
        for scale in aggregates.SCALES:
            for fn in (aggregates.monthly, aggregates.hourly):
                got = [r.as_dict() for r in fn(conn, "messina", scale=scale)]
                want = [r.as_dict() for r in fn(conn, "messina", scale=scale, source="minutes")]
                if len(got) != len(want):
                    return False
                for g, w in zip(got, want, strict=True):
                    for key, value in g.items():
                        if isinstance(value, float):
                            if not math.isclose(value, w[key], rel_tol=1e-12, abs_tol=1e-12):
                                print(f"   differs: {fn.__name__} {scale} {key}: {g} != {w}")
                                return False
                        elif value != w[key]:
                            print(f"   differs: {fn.__name__} {scale} {key}: {g} != {w}")
                            return False
    return True


def _with_conn(reader: Reader, fn: Callable[..., object]) -> object:
    with reader.connect() as conn:
        return fn(conn)


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    scale = 10 if quick else 1
    rng = np.random.default_rng(1)
    year = 525_600 // scale
    day = 1440 // scale
    month = 30 * 1440 // scale
    if argv == ["parts"]:
        with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp_name:
            _day_by_minute(Path(tmp_name), day if quick else 1440, rng)
        return
    print(
        f"store write throughput{' (quick: a tenth of the sizes)' if quick else ''}; "
        f"baseline = plain sqlite3 executemany into a bare table / one pq.write_table"
    )
    with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp_name:
        tmp = Path(tmp_name)
        _case("year of minutes", "minutes", _minutes(year, rng), tmp)
        _case("day of ships", "ships", _ships(day, rng), tmp)
        _case("month of ships", "ships", _ships(month, rng), tmp)
        # the whole Store.write path (both backends, local-time columns, checks) on a month of minutes + ships
        mins, ships = _minutes(month, rng), _ships(month, rng)
        with Store.open(
            data_dir=tmp / "both",
            database_url=f"sqlite:///{tmp}/both/deci.sqlite",
            area_timezones={"messina": "Europe/Rome"},
        ) as store:
            secs = _timed(lambda: store.write(mins, ships))
        print(
            f"-- Store.write, both backends: {len(mins):,} minutes + {len(ships):,} ships in {secs:.2f} s "
            f"= {(len(mins) + len(ships)) / secs:,.0f} rows/s",
            flush=True,
        )
        _aggregates_while_written(tmp, 60 * 1440 if quick else 525_600, 20 if quick else 60, rng)
        _day_by_minute(tmp, day, rng)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
