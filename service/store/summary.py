"""The hour summary ``hour_stats``, kept in the transaction that writes ``minutes``.

One row per (area, local date, local hour) with at least one stored minute
(the stored ``local_date`` / ``local_hour`` of :func:`service.store.local_time_columns`,
so the hours are the area's wall-clock hours: on the night clocks go back the
repeated hour is one row holding both passes; the skipped hour has none). A
row holds what the aggregates of :mod:`service.aggregates` need of its hour:

* ``minutes`` (the count), ``sum_``, ``min_`` and ``max_`` of ``ln_deci`` and of ``deci``;
* ``sum_n_ships`` and ``sum_n_moving`` (the hour's means for ``/daily?point=mean``);
* ``first_minute`` and its ``ln_deci``, ``deci``, ``n_ships``, ``n_moving`` (Figure 22).

These combine exactly across writes: counts and integer sums add, extremes take
the extreme, the first minute is the earlier one. Float sums add in another
order than a scan of the minutes would, so a mean read from the summary agrees
with the recomputation to rounding (relative 1e-12 on the tests' series), while
counts, extremes and first minutes are equal.

How a write keeps it (:func:`plan` before the minutes' upsert, :func:`apply` after,
both on the write transaction's connection):

* the write's minutes are grouped by hour (a later row of the same key replacing
  an earlier one, as the minutes' upsert does);
* an hour none of whose written minutes was stored before is *added*: one
  ``INSERT ... ON CONFLICT DO UPDATE`` that combines the stored row with the
  new minutes (count + count, min of mins, ...): ``O(hours written)``;
* on PostgreSQL the write holds a transaction lock per area it writes (writers of
  one area take turns, so a minute two of them write is found by the second);
* an hour with a minute stored again (a replay, a backfill run twice) is
  *recomputed* from its stored minutes after the upsert, because a replaced
  value cannot be taken out of a min or a max: the minutes within three hours
  of the written ones are read (every minute of a local hour is, :data:`SPAN`),
  grouped, and the rows replaced.

A store of an older version is filled from its minutes when it is migrated
(:func:`rebuild`, one local month of one area at a time).
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd
from sqlalchemy import Connection, String, case, select, text, type_coerce
from sqlalchemy.dialects import postgresql, sqlite

from service.store.schema import hour_stats, minutes

__all__ = ["HOUR_KEY", "Plan", "apply", "hour_rows", "plan", "rebuild", "recompute"]

HOUR_KEY = ("area", "local_date", "local_hour")
"""The key of ``hour_stats``."""

SPAN = pd.Timedelta(hours=3)
"""Every minute of a local hour lies within this of every other: an hour lasts one hour, and when clocks
go back it happens again at most two hours later (the largest shift in the time zone database,
Antarctica/Troll's; an hour repeated by the usual one-hour shift spans two UTC hours)."""

_VALUE_COLUMNS = [c.name for c in hour_stats.columns if c.name not in HOUR_KEY]
_MINUTE_SOURCE = ("area", "minute", "local_month", "local_date", "local_hour", "ln_deci", "deci", "n_ships",
                  "n_moving")
"""The columns of ``minutes`` the summary is computed from."""


Columns = dict[str, npt.NDArray[Any]]
"""Named columns of equal length (``minute``: int64 epoch nanoseconds, UTC)."""


def _columns(frame: pd.DataFrame) -> Columns:
    """The ``_MINUTE_SOURCE`` columns of a frame of minutes as plain arrays."""
    return {
        "area": frame["area"].to_numpy(dtype=object),
        "minute": pd.DatetimeIndex(frame["minute"]).tz_convert("UTC").as_unit("ns").asi8,
        "local_month": frame["local_month"].to_numpy(dtype=object),
        "local_date": frame["local_date"].to_numpy(dtype=object),
        "local_hour": frame["local_hour"].to_numpy(dtype=np.int64),
        "ln_deci": frame["ln_deci"].to_numpy(dtype=np.float64),
        "deci": frame["deci"].to_numpy(dtype=np.float64),
        "n_ships": frame["n_ships"].to_numpy(dtype=np.int64),
        "n_moving": frame["n_moving"].to_numpy(dtype=np.int64),
    }


def _take(cols: Columns, rows: npt.NDArray[Any]) -> Columns:
    return {name: values[rows] for name, values in cols.items()}


def _latest_sorted(cols: Columns) -> Columns:
    """The rows sorted by (area, minute), of each repeated (area, minute) the last one."""
    area, ns = cols["area"], cols["minute"]
    n = len(ns)
    if n <= 1:
        return cols
    area_codes = _codes(area)
    order = np.lexsort((np.arange(n), ns, area_codes))
    a, t = area_codes[order], ns[order]
    last = np.ones(n, dtype=bool)
    last[:-1] = (a[1:] != a[:-1]) | (t[1:] != t[:-1])
    return _take(cols, order[last])


def hour_rows(frame: pd.DataFrame) -> pd.DataFrame:
    """The ``hour_stats`` rows of some stored minutes, one per (area, local date, local hour).

    Parameters
    ----------
    frame : DataFrame
        Minutes with at least the columns of ``_MINUTE_SOURCE`` (``minute``:
        ``datetime64[ns, UTC]``); a later row with the same (area, minute)
        replaces an earlier one.

    Returns
    -------
    DataFrame
        The columns of ``hour_stats`` (``first_minute`` in UTC), ordered by
        its key; sums over each hour's minutes in time order.

    Notes
    -----
    Sorted by (area, local date, local hour, minute), each hour's minutes are
    one segment, in time order (the passes of a repeated hour need not follow
    each other: after a two-hour shift back, hours 1, 2, 1, 2 come in turn),
    and every column is one ``ufunc.reduceat`` over the segments' starts.
    """
    rows = pd.DataFrame(_hour_arrays(_latest_sorted(_columns(frame))))
    rows["first_minute"] = pd.to_datetime(rows["first_minute"].astype(np.int64), utc=True)
    return rows


def _codes(values: npt.NDArray[Any]) -> npt.NDArray[np.int64]:
    """Integer codes of ``values`` in their sort order."""
    codes: npt.NDArray[np.int64] = pd.factorize(values, sort=True)[0].astype(np.int64)
    return codes


def _hour_arrays(f: Columns) -> Columns:
    """:func:`hour_rows` of minutes with unique (area, minute) keys, as arrays."""
    n = len(f["area"])
    if not n:
        return {c.name: np.zeros(0, dtype=object) for c in hour_stats.columns}
    if n > 1:
        f = _take(f, np.lexsort((f["minute"], f["local_hour"], _codes(f["local_date"]), _codes(f["area"]))))
    area, date, hour = f["area"], f["local_date"], f["local_hour"]
    new = np.ones(n, dtype=bool)
    new[1:] = (area[1:] != area[:-1]) | (date[1:] != date[:-1]) | (hour[1:] != hour[:-1])
    starts = np.flatnonzero(new)
    ln, deci, ships, moving = f["ln_deci"], f["deci"], f["n_ships"], f["n_moving"]

    def seg(ufunc: np.ufunc, values: npt.NDArray[Any]) -> npt.NDArray[Any]:
        return ufunc.reduceat(values, starts)

    return {
        "area": area[starts],
        "local_date": date[starts],
        "local_hour": hour[starts],
        "local_month": f["local_month"][starts],
        "minutes": np.diff(np.append(starts, n)),
        "sum_ln_deci": seg(np.add, ln),
        "min_ln_deci": seg(np.minimum, ln),
        "max_ln_deci": seg(np.maximum, ln),
        "sum_deci": seg(np.add, deci),
        "min_deci": seg(np.minimum, deci),
        "max_deci": seg(np.maximum, deci),
        "sum_n_ships": seg(np.add, ships),
        "sum_n_moving": seg(np.add, moving),
        "first_minute": f["minute"][starts],
        "first_ln_deci": ln[starts],
        "first_deci": deci[starts],
        "first_n_ships": ships[starts],
        "first_n_moving": moving[starts],
    }


def _utc(ns: int) -> datetime:
    return (_EPOCH + timedelta(microseconds=ns // 1000)).replace(tzinfo=UTC)


_EPOCH = datetime(1970, 1, 1)


def _records(rows: Columns) -> list[dict[str, Any]]:
    """:func:`_hour_arrays` as Core parameters (Python ints, floats, strs and UTC datetimes)."""
    cols = {name: values.tolist() for name, values in rows.items()}  # numpy scalars to int, float, str
    cols["first_minute"] = [_utc(t) for t in cols["first_minute"]]
    names = list(cols)
    return [dict(zip(names, values, strict=True)) for values in zip(*(cols[n] for n in names), strict=True)]


def _insert(conn: Connection) -> Any:
    return postgresql.insert(hour_stats) if conn.dialect.name == "postgresql" else sqlite.insert(hour_stats)


def _lesser(new: Any, old: Any) -> Any:
    return case((new < old, new), else_=old)


def _greater(new: Any, old: Any) -> Any:
    return case((new > old, new), else_=old)


_STATEMENTS: dict[tuple[str, str], Any] = {}


def _statement(conn: Connection, kind: str) -> Any:
    """The ``add`` or ``replace`` upsert for the connection's dialect, built once."""
    key = (conn.dialect.name, kind)
    if key not in _STATEMENTS:
        _STATEMENTS[key] = _add_statement(conn) if kind == "add" else _replace_statement(conn)
    return _STATEMENTS[key]


def _add_statement(conn: Connection) -> Any:
    """``INSERT ... ON CONFLICT DO UPDATE`` combining a stored hour with new minutes of it."""
    stmt = _insert(conn)
    new, old = stmt.excluded, hour_stats.c
    earlier = new.first_minute < old.first_minute
    set_ = {
        "local_month": new.local_month,
        "minutes": old.minutes + new.minutes,
        "sum_ln_deci": old.sum_ln_deci + new.sum_ln_deci,
        "min_ln_deci": _lesser(new.min_ln_deci, old.min_ln_deci),
        "max_ln_deci": _greater(new.max_ln_deci, old.max_ln_deci),
        "sum_deci": old.sum_deci + new.sum_deci,
        "min_deci": _lesser(new.min_deci, old.min_deci),
        "max_deci": _greater(new.max_deci, old.max_deci),
        "sum_n_ships": old.sum_n_ships + new.sum_n_ships,
        "sum_n_moving": old.sum_n_moving + new.sum_n_moving,
    }
    for name in ("first_minute", "first_ln_deci", "first_deci", "first_n_ships", "first_n_moving"):
        set_[name] = case((earlier, new[name]), else_=old[name])  # SET reads the row as it was
    return stmt.on_conflict_do_update(index_elements=list(HOUR_KEY), set_=set_)


def _replace_statement(conn: Connection) -> Any:
    """``INSERT ... ON CONFLICT DO UPDATE`` replacing a stored hour by one recomputed from its minutes."""
    stmt = _insert(conn)
    return stmt.on_conflict_do_update(
        index_elements=list(HOUR_KEY), set_={name: stmt.excluded[name] for name in _VALUE_COLUMNS}
    )


@dataclass(frozen=True)
class Plan:
    """What one write does to ``hour_stats`` (see the module docstring)."""

    add: Columns
    """``hour_stats`` rows (as columns) of the hours none of whose written minutes was stored before."""
    again: Columns
    """The written minutes (``_MINUTE_SOURCE`` columns) of the other hours."""


def plan(conn: Connection, frame: pd.DataFrame) -> Plan:
    """Split a write of minutes (``MINUTE_COLUMNS``) into hours to add and hours to recompute.

    Run on the write transaction's connection *before* the minutes' upsert: it
    looks up which of the written minutes are already stored (a key range
    read per area, of the written span).
    """
    f = _latest_sorted(_columns(frame))
    area, ns = f["area"], f["minute"]
    n = len(ns)
    if conn.dialect.name == "postgresql":
        _lock_areas(conn, sorted(set(area.tolist())))
    stored = np.zeros(n, dtype=bool)
    c = minutes.c
    bounds = np.flatnonzero(np.append(True, area[1:] != area[:-1])).tolist() + [n]
    for lo, hi in itertools.pairwise(bounds):  # f is sorted by area, then minute
        found = conn.execute(
            select(_raw_minute()).where(c.area == area[lo], c.minute >= _utc(int(ns[lo])),
                                        c.minute <= _utc(int(ns[hi - 1])))
        ).scalars().all()
        if found:
            stored[lo:hi] = np.isin(ns[lo:hi], _epoch_ns(found))
    if not stored.any():
        return Plan(add=_hour_arrays(f), again=_take(f, np.zeros(0, dtype=np.int64)))
    key = pd.MultiIndex.from_arrays([f[k] for k in HOUR_KEY])
    dirty = np.asarray(key.isin(key[stored]))
    return Plan(add=_hour_arrays(_take(f, np.flatnonzero(~dirty))), again=_take(f, np.flatnonzero(dirty)))


_PG_LOCK_SPACE = 0x0DEC2
"""The first key of the (int, int) advisory locks serialising writers of one area on PostgreSQL."""


def _lock_areas(conn: Connection, areas: Sequence[str]) -> None:
    """Serialise writers of the same areas until the transaction ends (PostgreSQL).

    Under READ COMMITTED two transactions writing the same new minute would both find it absent
    and both add it to its hour; holding the area's lock from before that look-up until the
    commit makes the second one see the first one's minutes. Taken in name order (no deadlock).
    """
    for name in areas:
        key = int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:4], "big", signed=True)
        conn.execute(text("SELECT pg_advisory_xact_lock(:space, :key)"), {"space": _PG_LOCK_SPACE, "key": key})


def apply(conn: Connection, step: Plan) -> None:
    """Add and recompute the hours of a :func:`plan`, *after* the minutes' upsert (same transaction)."""
    if len(step.add["area"]):
        conn.execute(_statement(conn, "add"), _records(step.add))
    if len(step.again["area"]):
        recompute(conn, step.again)


def _ranges(times: Sequence[int], pad_ns: int) -> list[tuple[int, int]]:
    """Merged ``[t - pad, t + pad]`` intervals of sorted epoch-ns times."""
    out: list[tuple[int, int]] = []
    for t in times:
        lo, hi = t - pad_ns, t + pad_ns
        if out and lo <= out[-1][1]:
            out[-1] = (out[-1][0], hi)
        else:
            out.append((lo, hi))
    return out


def _raw_minute() -> Any:
    """``minutes.minute`` as the driver gives it (SQLite's text, PostgreSQL's datetime), parsed in bulk."""
    return type_coerce(minutes.c.minute, String()).label("minute")


def _epoch_ns(values: Sequence[Any]) -> npt.NDArray[np.int64]:
    """Driver values of ``minutes.minute`` as int64 epoch nanoseconds (UTC)."""
    if not len(values):
        return np.zeros(0, dtype=np.int64)
    ns: npt.NDArray[np.int64] = pd.DatetimeIndex(
        pd.to_datetime(list(values), utc=True, format="ISO8601")).as_unit("ns").asi8
    return ns


def _read_source(conn: Connection, *conditions: Any) -> Columns:
    c = minutes.c
    picked = [_raw_minute() if n == "minute" else c[n] for n in _MINUTE_SOURCE]
    rows = conn.execute(select(*picked).where(*conditions)).all()
    cols = list(zip(*rows, strict=True)) if rows else [() for _ in _MINUTE_SOURCE]
    kinds = {"area": object, "local_month": object, "local_date": object, "local_hour": np.int64,
             "ln_deci": np.float64, "deci": np.float64, "n_ships": np.int64, "n_moving": np.int64}
    out: Columns = {}
    for name, values in zip(_MINUTE_SOURCE, cols, strict=True):
        out[name] = _epoch_ns(values) if name == "minute" else np.asarray(values, dtype=kinds[name])
    return out


def recompute(conn: Connection, written: Columns) -> int:
    """Recompute from ``minutes`` the hours holding the given minutes and replace their rows.

    Parameters
    ----------
    conn : sqlalchemy.Connection
    written : dict of arrays
        ``area``, ``minute`` (int64 epoch ns, UTC), ``local_date``,
        ``local_hour`` of minutes that are stored.

    Returns
    -------
    int
        The hours replaced.
    """
    c = minutes.c
    pad = int(SPAN.value)
    replaced = 0
    for area in sorted(set(written["area"].tolist())):
        mine = written["area"] == area
        wanted = set(zip(written["local_date"][mine].tolist(), written["local_hour"][mine].tolist(), strict=True))
        times = np.unique(written["minute"][mine]).tolist()
        parts = [
            _read_source(conn, c.area == area, c.minute >= _utc(lo), c.minute <= _utc(hi))
            for lo, hi in _ranges(times, pad)
        ]
        source = {name: np.concatenate([p[name] for p in parts]) for name in _MINUTE_SOURCE}
        keep = np.fromiter(
            ((d, h) in wanted for d, h in zip(source["local_date"].tolist(), source["local_hour"].tolist(), strict=True)),
            dtype=bool, count=len(source["area"]),
        )
        rows = _hour_arrays(_latest_sorted(_take(source, np.flatnonzero(keep))))
        if len(rows["area"]):
            conn.execute(_statement(conn, "replace"), _records(rows))
        replaced += len(rows["area"])
    return replaced


def rebuild(conn: Connection, areas: Iterable[str] | None = None) -> int:
    """Fill ``hour_stats`` from the stored minutes (of ``areas``, or of every area), replacing its rows.

    Read one (area, local month) at a time, so memory stays a month of minutes.

    Returns
    -------
    int
        The hour rows written.
    """
    c = minutes.c
    if areas is None:
        areas = [a for (a,) in conn.execute(select(c.area).distinct())]
    written = 0
    for area in areas:
        months = [m for (m,) in conn.execute(select(c.local_month).where(c.area == area).distinct())]
        for month in sorted(months):
            rows = _hour_arrays(_latest_sorted(_read_source(conn, c.area == area, c.local_month == month)))
            if len(rows["area"]):
                conn.execute(_statement(conn, "replace"), _records(rows))
            written += len(rows["area"])
    return written

