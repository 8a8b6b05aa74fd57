"""What the API says about a minute beyond its number: context, top contributors, explanation.

:class:`RiskViews` computes, from the store (:class:`service.store.read.Reader`)
with :mod:`service.risk.context` and :mod:`service.risk.explain`:

* :meth:`RiskViews.context` of one stored minute: its baseline (same local
  hour, ``baseline_days`` before it) and trend window read by key, then
  :func:`~service.risk.context.minute_context`; memoised per ``(area, minute,
  ln_deci)``, so ``/live``, ``/overview`` and ``/metrics`` compute it once per
  new minute of an area, not once per request;
* :meth:`RiskViews.explain` of one minute's stored ships (``top`` and the
  sentence), memoised the same way (those two only: the per-ship
  explanation is large and is dropped once they are made);
* :meth:`RiskViews.context_page` of a page of ``/minutes``: one
  :func:`~service.risk.context.context_frame` call over the page and the
  ``baseline_days`` before its first minute.

Everything here is synchronous (run it in a worker thread) and thread-safe.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import pandas as pd

from ingest.units import EARTH_RADIUS_M
from service.api.params import utc
from service.risk.context import (
    TREND_MS,
    ContextParams,
    MinuteContext,
    context_frame,
    local_hour,
    minute_context,
)
from service.risk.explain import explain_ships
from service.settings import Settings
from service.store.read import Reader

MEMO_SIZE = 512
"""Entries kept by each memo (a few per area: the newest minutes asked for)."""


def minute_ms(minute: datetime) -> int:
    """Epoch milliseconds of a stored (UTC) minute."""
    return int(utc(minute).timestamp() * 1000)


class _Memo:
    """A small thread-safe LRU of computed values."""

    def __init__(self, size: int = MEMO_SIZE) -> None:
        self._size = size
        self._items: OrderedDict[tuple, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple) -> Any:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: tuple, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._size:
                self._items.popitem(last=False)


def local_months(start: datetime, end: datetime, tz: ZoneInfo) -> list[str]:
    """Every local month (YYYY-MM, as the stored ``local_month``) from ``start`` to ``end`` in ``tz``."""
    first, last = start.astimezone(tz), end.astimezone(tz)
    year, month = first.year, first.month
    out = []
    while (year, month) <= (last.year, last.month):
        out.append(f"{year:04d}-{month:02d}")
        year, month = (year + 1, 1) if month == 12 else (year, month + 1)
    return out


class HourHistory:
    """The stored ``ln_deci`` of an area's local hour over some local months, kept across new minutes.

    The baseline of a minute's context is the minutes of the same local hour over the
    ``baseline_days`` before it (:mod:`service.risk.context`): some 1,700 rows for 28 days, and
    the next minute of that hour needs the same rows plus one. Each ``(area, local_hour,
    local_months)`` is read whole once (:meth:`Reader.hour_values`, by its index); then, while
    the store's edit count stays (``deci_meta.edits``: every write since stored only minutes
    after its area's newest, see :meth:`Reader.edit_count`), no kept row can have changed, and
    only the minutes stored after the newest kept one are read. When the count moves, the next
    read is whole again. The count is read before the rows, so rows newer than it only make a
    later read whole once more.

    Thread-safe: one lock around each read (after the first, a read is a key look-up of the
    minutes since the newest kept one). At most ``size`` keys are kept (a :class:`_Memo`).
    """

    def __init__(self, reader: Reader, size: int = 256) -> None:
        self.reader = reader
        self._kept = _Memo(size)  # key -> (edit count, newest minute read, {minute ms: ln_deci})
        self._lock = threading.Lock()

    def values(self, area: str, hour: int, months: Sequence[str], start_ms: int, end_ms: int) -> dict[int, float]:
        """``{minute ms: ln_deci}`` of the stored minutes of ``area`` at local ``hour`` in
        ``[start_ms, end_ms)``; ``months`` are every local month that range touches."""
        key = (area, int(hour), tuple(months))
        with self._lock:
            edits = self.reader.edit_count()
            kept = self._kept.get(key)
            if kept is not None and kept[0] == edits and kept[1] is not None:
                rows = self.reader.hour_values(area, hour, months, after=kept[1])
                data, newest = kept[2], kept[1]
            else:
                rows = self.reader.hour_values(area, hour, months)
                data, newest = {}, None
            for t, _ in rows:
                newest = t if newest is None or t > newest else newest
            data.update((minute_ms(t), v) for t, v in rows)
            self._kept.put(key, (edits, newest, data))
            return {t: v for t, v in data.items() if start_ms <= t < end_ms}


class RiskViews:
    """Context and explanation of stored minutes, per area (see the module docstring)."""

    def __init__(self, reader: Reader, settings: Settings) -> None:
        self.reader = reader
        self.timezones = {a.name: a.timezone for a in settings.areas}
        self.params = {a.name: ContextParams.from_settings(settings, a.name) for a in settings.areas}
        self.earth_radius_m = float(settings.engine.earth_radius_m)
        self._contexts = _Memo()
        self._explanations = _Memo()
        self._summaries = _Memo()
        self._hours = HourHistory(reader)

    # ------------------------------------------------------------------ /live

    def summary(self, area: str, minute: datetime, ln_deci: float, n_ships: int) -> dict[str, Any]:
        """``{"context": {...}, "top": [...], "explanation": ...}`` of a stored minute: what ``/live`` adds."""
        context = self.context(area, minute, ln_deci)
        explained = self.explain(area, minute, n_ships)
        out = {"context": context.as_dict(), "top": explained["top"], "explanation": explained["explanation"]}
        self._summaries.put((area, utc(minute), float(ln_deci)), out)
        return out

    # ------------------------------------------------------------------ context

    def context(self, area: str, minute: datetime, ln_deci: float) -> MinuteContext:
        """The context of one stored minute of ``area`` (memoised; see the module docstring)."""
        at = utc(minute)
        key = (area, at, float(ln_deci))
        found = self._contexts.get(key)
        if found is not None:
            return found
        params = self.params[area]
        tz = self.timezones[area]
        start = at - timedelta(milliseconds=params.baseline_ms)
        trend_start = at - timedelta(milliseconds=TREND_MS)
        hour = local_hour(minute_ms(at), ZoneInfo(tz))
        found = self._hours.values(area, hour, local_months(start, at, ZoneInfo(tz)), minute_ms(start), minute_ms(at))
        found.update((minute_ms(t), v) for t, v in self.reader.trend_values(area, at, trend_start=trend_start))
        times = sorted(found)
        ctx = minute_context(minute_ms(at), float(ln_deci), times, [found[t] for t in times], tz, params)
        self._contexts.put(key, ctx)
        return ctx

    def context_cached(self, area: str, minute: datetime, ln_deci: float) -> MinuteContext | None:
        """:meth:`context` when already computed, else None (no store read: safe on the event loop)."""
        found: MinuteContext | None = self._contexts.get((area, utc(minute), float(ln_deci)))
        return found

    def context_page(self, area: str, rows: Sequence[tuple[Any, ...]]) -> list[dict[str, Any]]:
        """The ``context`` objects of a page of ``/minutes`` rows (tuples, minute then deci, ln_deci, ...).

        One read of the stored minutes from ``baseline_days`` before the page's
        first minute to its last, and one vectorised
        :func:`~service.risk.context.context_frame` call.
        """
        if not rows:
            return []
        params = self.params[area]
        first = utc(rows[0][0])
        last = utc(rows[-1][0])
        lookback = max(params.baseline_ms, TREND_MS)
        times, values = self.reader.minute_values(area, first - timedelta(milliseconds=lookback), last)
        history = pd.DataFrame(
            {
                "minute": [minute_ms(t) for t in times] + [minute_ms(r[0]) for r in rows],
                "ln_deci": values + [float(r[2]) for r in rows],
            }
        ).drop_duplicates("minute", keep="last")
        frame = context_frame(history, self.timezones[area], params, since=pd.Timestamp(first))
        index = {int(ms): i for i, ms in enumerate(pd.DatetimeIndex(frame["minute"]).as_unit("ms").asi8)}
        pct = frame["percentile"].to_numpy()
        level = frame["level"].to_numpy()
        n = frame["baseline_minutes"].to_numpy()
        trend = frame["trend_15m"].to_numpy()
        out = []
        for r in rows:
            i = index[minute_ms(r[0])]
            out.append({
                "percentile": None if math.isnan(pct[i]) else float(pct[i]),
                "level": str(level[i]),
                "baseline_minutes": int(n[i]),
                "trend_15m": None if math.isnan(trend[i]) else float(trend[i]),
            })
        return out

    # ------------------------------------------------------------------ explanation

    def explain(self, area: str, minute: datetime, n_ships: int) -> dict[str, Any]:
        """``{"top": [...], "explanation": str | None}`` of a stored minute.

        ``explanation`` is None (and ``top`` empty) when the minute has ships
        but the store keeps no per-ship rows (``store.write_ships = false``).

        Only ``top`` and the sentence are memoised, never the per-ship
        :class:`~service.risk.explain.Explanation`: its ``neighbours`` hold one
        Python int per ship pair inside a radius (some 80,000 for a
        300-ship minute, about 10 MiB resident each), and a memo of
        :data:`MEMO_SIZE` of them grew the server by that much per new minute.
        Nor are the neighbours of the other ships looked for (``top_only``).
        """
        at = utc(minute)
        key = (area, at)
        found = self._explanations.get(key)
        if found is not None:
            return found
        rows = self.reader.minute_ships(area, at)
        explained = explain_rows(rows, n_ships, earth_radius_m=self.earth_radius_m, top_only=True)
        out = {"top": explained["top"], "explanation": explained["explanation"]}
        self._explanations.put(key, out)
        return out


def explain_rows(rows: list[dict[str, Any]], n_ships: int, *, earth_radius_m: float = EARTH_RADIUS_M,
                 top_only: bool = False) -> dict[str, Any]:
    """:func:`RiskViews.explain` of already-read ``ships`` rows (the snapshot route reads them itself), with
    ``ships``, the :class:`~service.risk.explain.Explanation` (``top_only``: of
    :func:`~service.risk.explain.explain_snapshot`)."""
    if not rows and n_ships > 0:
        return {"top": [], "explanation": None, "ships": None}
    frame = pd.DataFrame(rows, columns=list(rows[0]) if rows else
                         ["mmsi", "x_deg", "y_deg", "radius_deg", "deci", "k", "lon", "lat", "sog_knots", "length_m"])
    for col in ("radius_deg", "sog_knots", "length_m"):
        if col in frame:
            frame[col] = pd.to_numeric(frame[col], errors="coerce").astype("float64")
    if "radius_deg" in frame:
        frame["radius_deg"] = frame["radius_deg"].fillna(float("inf"))  # stored null = infinite radius
    ex = explain_ships(frame, earth_radius_m=earth_radius_m, top_only=top_only)
    return {"top": ex.top(), "explanation": ex.sentence(), "ships": ex}
