"""Store write throughput: a year of minute rows, a day and a month of ship rows.

For each, the rows/s of the store's SQLite upsert and Parquet day-file writes,
and the ratio against a baseline measured in the same run on the same data:
plain ``sqlite3`` ``executemany`` of an ``INSERT`` into a bare table (no key,
no upsert, values already Python tuples), and one ``pyarrow.parquet.write_table``
of the whole table. Also the rewrite of the same rows (the upsert/merge path)
and the read-back of the year.

``python -m tests.benchmarks store``; ``DECI_BENCH_QUICK=1`` runs a tenth of
the sizes.
"""

from __future__ import annotations

import os
import sqlite3
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from service.store import Store
from service.store.parquet import MINUTES_SCHEMA, SHIPS_SCHEMA

SHIPS_PER_MINUTE = 30  # ~16 million ship rows a year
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


def _ships(n_minutes: int, rng: np.random.Generator) -> pd.DataFrame:
    n = n_minutes * SHIPS_PER_MINUTE
    minute = START + pd.to_timedelta(np.repeat(np.arange(n_minutes), SHIPS_PER_MINUTE), unit="min")
    sog = rng.uniform(0, 25, n)
    sog[::9] = np.nan
    return pd.DataFrame(
        {
            "area": "messina",
            "minute": minute,
            "mmsi": np.tile(np.arange(SHIPS_PER_MINUTE, dtype=np.int64) + 247_000_000, n_minutes),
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


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    scale = 10 if quick else 1
    rng = np.random.default_rng(1)
    year = 525_600 // scale
    day = 1440 // scale
    month = 30 * 1440 // scale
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


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
