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
* an hour with a minute stored again (a replay, a backfill run twice) is
  *recomputed* from its stored minutes after the upsert, because a replaced
  value cannot be taken out of a min or a max: the minutes within two hours
  of the written ones are read (every minute of a local hour is), grouped, and
  the rows replaced.

A store of an older version is filled from its minutes when it is migrated
(:func:`rebuild`, one local month of one area at a time).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import Connection, case, select
from sqlalchemy.dialects import postgresql, sqlite

from service.store.schema import hour_stats, minutes

__all__ = ["HOUR_KEY", "Plan", "apply", "hour_rows", "plan", "rebuild", "recompute"]

HOUR_KEY = ("area", "local_date", "local_hour")
"""The key of ``hour_stats``."""

SPAN = pd.Timedelta(hours=2)
"""Every minute of a local hour lies within this of every other (a repeated hour spans two UTC hours)."""

_VALUE_COLUMNS = [c.name for c in hour_stats.columns if c.name not in HOUR_KEY]
_MINUTE_SOURCE = ("area", "minute", "local_month", "local_date", "local_hour", "ln_deci", "deci", "n_ships",
                  "n_moving")
"""The columns of ``minutes`` the summary is computed from."""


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
        The columns of ``hour_stats``; sums over the hour's minutes in time
        order.
    """
    f = frame.loc[:, list(_MINUTE_SOURCE)].drop_duplicates(["area", "minute"], keep="last")
    f = f.sort_values(["area", "minute"], kind="stable")
    g = f.groupby(list(HOUR_KEY), sort=True)
    out = g.agg(
        local_month=("local_month", "first"),
        minutes=("minute", "size"),
        sum_ln_deci=("ln_deci", "sum"),
        min_ln_deci=("ln_deci", "min"),
        max_ln_deci=("ln_deci", "max"),
        sum_deci=("deci", "sum"),
        min_deci=("deci", "min"),
        max_deci=("deci", "max"),
        sum_n_ships=("n_ships", "sum"),
        sum_n_moving=("n_moving", "sum"),
        first_minute=("minute", "first"),
        first_ln_deci=("ln_deci", "first"),
        first_deci=("deci", "first"),
        first_n_ships=("n_ships", "first"),
        first_n_moving=("n_moving", "first"),
    ).reset_index()
    return out[[c.name for c in hour_stats.columns]]


def _records(rows: pd.DataFrame) -> list[dict[str, Any]]:
    """Rows as Core parameters (Python ints, floats, strs and UTC datetimes)."""
    out: list[dict[str, Any]] = []
    if rows.empty:
        return out
    cols: dict[str, list[Any]] = {}
    for name in rows.columns:
        series = rows[name]
        if isinstance(series.dtype, pd.DatetimeTZDtype):
            cols[name] = list(pd.DatetimeIndex(series).to_pydatetime())
        elif series.dtype.kind in "iu":
            cols[name] = [int(v) for v in series.to_numpy(dtype=np.int64)]
        elif series.dtype.kind == "f":
            cols[name] = [float(v) for v in series.to_numpy(dtype=np.float64)]
        else:
            cols[name] = [str(v) for v in series.tolist()]
    names = list(cols)
    for values in zip(*(cols[n] for n in names), strict=True):
        out.append(dict(zip(names, values, strict=True)))
    return out


def _insert(conn: Connection) -> Any:
    return postgresql.insert(hour_stats) if conn.dialect.name == "postgresql" else sqlite.insert(hour_stats)


def _lesser(new: Any, old: Any) -> Any:
    return case((new < old, new), else_=old)


def _greater(new: Any, old: Any) -> Any:
    return case((new > old, new), else_=old)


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

    add: pd.DataFrame
    """``hour_stats`` rows of the hours none of whose written minutes was stored before."""
    again: pd.DataFrame
    """``(area, minute, local_date, local_hour)`` of the written minutes of the other hours."""


def plan(conn: Connection, frame: pd.DataFrame) -> Plan:
    """Split a write of minutes (``MINUTE_COLUMNS``) into hours to add and hours to recompute.

    Run on the write transaction's connection *before* the minutes' upsert: it
    looks up which of the written minutes are already stored (a key range
    read per area, of the written span).
    """
    f = frame.loc[:, list(_MINUTE_SOURCE)].drop_duplicates(["area", "minute"], keep="last")
    f = f.assign(minute=f["minute"].astype("datetime64[ns, UTC]"))
    stored = np.zeros(len(f), dtype=bool)
    c = minutes.c
    for area, rows in f.groupby("area", sort=False).groups.items():
        part = f.loc[rows, "minute"]
        lo, hi = part.min(), part.max()
        found = conn.execute(
            select(c.minute).where(c.area == area, c.minute >= lo.to_pydatetime(), c.minute <= hi.to_pydatetime())
        ).scalars().all()
        if found:
            have = pd.DatetimeIndex(found).tz_convert("UTC").as_unit("ns").asi8
            mask = np.isin(pd.DatetimeIndex(part).as_unit("ns").asi8, have)
            stored[f.index.get_indexer(rows)] = mask
    if not stored.any():
        return Plan(add=hour_rows(f), again=f.iloc[:0][["area", "minute", "local_date", "local_hour"]])
    key = pd.MultiIndex.from_frame(f[list(HOUR_KEY)])
    dirty = key.isin(key[stored])
    return Plan(add=hour_rows(f[~dirty]), again=f.loc[dirty, ["area", "minute", "local_date", "local_hour"]])


def apply(conn: Connection, step: Plan) -> None:
    """Add and recompute the hours of a :func:`plan`, *after* the minutes' upsert (same transaction)."""
    if not step.add.empty:
        conn.execute(_add_statement(conn), _records(step.add))
    if not step.again.empty:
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


def _read_source(conn: Connection, *conditions: Any) -> pd.DataFrame:
    c = minutes.c
    rows = conn.execute(select(*(c[n] for n in _MINUTE_SOURCE)).where(*conditions)).all()
    frame = pd.DataFrame(rows, columns=list(_MINUTE_SOURCE))
    frame["minute"] = pd.to_datetime(frame["minute"], utc=True).astype("datetime64[ns, UTC]")
    return frame


def recompute(conn: Connection, written: pd.DataFrame) -> int:
    """Recompute from ``minutes`` the hours holding the given minutes and replace their rows.

    Parameters
    ----------
    conn : sqlalchemy.Connection
    written : DataFrame
        ``area``, ``minute`` (UTC), ``local_date``, ``local_hour`` of minutes
        that are stored.

    Returns
    -------
    int
        The hours replaced.
    """
    c = minutes.c
    pad = int(SPAN.value)
    replaced = 0
    for area, part in written.groupby("area", sort=False):
        wanted = set(zip(part["local_date"], part["local_hour"].astype(int), strict=True))
        times = np.unique(pd.DatetimeIndex(part["minute"]).as_unit("ns").asi8).tolist()
        frames = []
        for lo, hi in _ranges(times, pad):
            frames.append(_read_source(
                conn, c.area == area,
                c.minute >= pd.Timestamp(lo, tz="UTC").to_pydatetime(),
                c.minute <= pd.Timestamp(hi, tz="UTC").to_pydatetime(),
            ))
        source = pd.concat(frames, ignore_index=True)
        keep = [(d, int(h)) in wanted for d, h in zip(source["local_date"], source["local_hour"], strict=True)]
        rows = hour_rows(source[keep])
        if not rows.empty:
            conn.execute(_replace_statement(conn), _records(rows))
        replaced += len(rows)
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
            rows = hour_rows(_read_source(conn, c.area == area, c.local_month == month))
            if not rows.empty:
                conn.execute(_replace_statement(conn), _records(rows))
            written += len(rows)
    return written

