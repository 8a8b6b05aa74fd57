"""The pipeline: ingest -> snapshots -> engine -> store, what the live worker and the backfill share.

Both paths use the same code for each step: :class:`ingest.nmea.NmeaDecoder`
(or the export readers) for records, :func:`ingest.snapshots.build_snapshots`
for the snapshots and their radii, :func:`service.compute.compute_minutes` for
DECI, and :class:`service.store.Store` for the writes. Snapshots are causal
(a minute only looks at reports before its end), so a live worker fed a file
in time order (:mod:`service.live`) and a backfill of the same file
(:mod:`service.backfill`) write the same rows.

This module holds the steps both paths take: :class:`Pipeline` (areas,
snapshot parameters, store, and the compute step), the ``ingest_stats`` rows
of per-minute :class:`ingest.counts.MinuteCounts`, the metrics of closed
minutes (:class:`StoredMeter`) and the classification of input files.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ingest.areas import Area, areas_from_config
from ingest.counts import MinuteCounts
from ingest.errors import InputError, SourceError
from ingest.exports import detect_format
from ingest.nmea import iter_lines
from ingest.schema import empty_frame
from ingest.snapshots import SnapshotParams, build_snapshots
from ingest.units import floor_minute_ms
from service.compute import compute_minutes, position_noise_deg
from service.settings import Settings
from service.store import Store
from service.store.schema import STATS_COLUMNS


@dataclass
class Pipeline:
    """What both paths need: areas, snapshot parameters, the store."""

    settings: Settings
    areas: list[Area]
    params: SnapshotParams
    store: Store

    @property
    def coord_modes(self) -> dict[str, str]:
        return {a.name: a.coord_mode for a in self.areas}

    @classmethod
    def open(cls, settings: Settings, *, area_names: Sequence[str] | None = None, store: Store | None = None) -> Pipeline:
        dumped = settings.model_dump()
        areas = areas_from_config(
            dumped["areas"], settings.config_dir, settings.engine.coord_mode,
            earth_radius_m=settings.engine.earth_radius_m,
        )
        if not areas:
            raise InputError("no [[areas]] configured: add at least one sea area to the config file")
        if area_names:
            known = {a.name for a in areas}
            unknown = [n for n in area_names if n not in known]
            if unknown:
                raise InputError(
                    f"unknown area(s) {', '.join(unknown)}; configured: {', '.join(sorted(known))}",
                    details={"parameter": "area"},
                )
            areas = [a for a in areas if a.name in set(area_names)]
        params = SnapshotParams.from_settings(dumped["snapshot"], dumped["engine"])
        if store is None:
            from service.store import open_store

            store = open_store(settings)
        return cls(settings, areas, params, store)

    def compute(self, positions: pd.DataFrame, statics: pd.DataFrame, start_ms: int, end_ms: int,
                timings: dict[str, float] | None = None):
        """Snapshots of ``[start_ms, end_ms)`` and their per-minute results (seconds added to ``timings``)."""
        t0 = time.perf_counter()
        snaps = build_snapshots(positions, statics, self.areas, self.params, start_ms=start_ms, end_ms=end_ms)
        t1 = time.perf_counter()
        result = compute_minutes(snaps, self.coord_modes, position_noise_deg=position_noise_deg(self.settings))
        if timings is not None:
            timings["snapshots_s"] = timings.get("snapshots_s", 0.0) + t1 - t0
            timings["engine_s"] = timings.get("engine_s", 0.0) + time.perf_counter() - t1
        return result


# --------------------------------------------------------------------------- ingest_stats rows


def stats_frame(source: str, per_minute: Mapping[int, MinuteCounts], minutes_ms: Iterable[int]) -> pd.DataFrame:
    """``ingest_stats`` rows (``STATS_COLUMNS``) of ``source`` for the minutes ``minutes_ms`` of ``per_minute``."""
    rows = []
    for m in minutes_ms:
        c = per_minute[m]
        rows.append({
            "source": source,
            "minute": pd.Timestamp(m, unit="ms", tz="UTC"),
            "messages": c.messages, "positions": c.positions, "statics": c.statics, "duplicates": c.duplicates,
            "late": c.late, "rejected": c.rejected, "rejects_json": c.rejects_json(),
            "warnings_json": c.warnings_json(),
        })
    if not rows:
        return empty_frame(STATS_COLUMNS)
    return pd.DataFrame(rows).astype(STATS_COLUMNS)


def export_stats(source: str, pos: pd.DataFrame, st: pd.DataFrame) -> pd.DataFrame:
    """``ingest_stats`` rows of an export: positions and statics per minute (vectorised)."""
    counts = [
        pd.Series(floor_minute_ms(frame["time_ms"].to_numpy(dtype=np.int64))).value_counts()
        for frame in (pos, st)
    ]
    per = pd.concat(counts, axis=1, keys=["positions", "statics"]).fillna(0).astype(np.int64).sort_index()
    if per.empty:
        return empty_frame(STATS_COLUMNS)
    return pd.DataFrame({
        "source": source, "minute": pd.to_datetime(per.index.to_numpy(), unit="ms", utc=True),
        "messages": per["positions"].to_numpy(), "positions": per["positions"].to_numpy(),  # one row, one message
        "statics": per["statics"].to_numpy(), "duplicates": 0, "late": 0, "rejected": 0, "rejects_json": "{}",
        "warnings_json": "{}",  # an export's rejects and field warnings are counted per file (the backfill report)
    }).astype(STATS_COLUMNS)


# --------------------------------------------------------------------------- metrics


class StoredMeter:
    """Adds what a write stored to the counters of :mod:`service.metrics`, each row once.

    The live worker rewrites the ``ingest_stats`` rows of the last hour on every close (late
    reports still add to them), so adding every written row to the counters would count a minute
    once per close (the counters read ~17 times the stored sums). This meter remembers, per
    minute, the counts it has already added and adds only the difference: after any sequence of
    writes ``deci_ingest_messages_total{source}`` equals ``SUM(messages)`` of the rows this process
    wrote (likewise positions, rejects by reason with ``late``, and field warnings), and
    ``deci_minutes_computed_total{area}`` the ``minutes`` rows it wrote.
    """

    def __init__(self, source: str) -> None:
        self.source = source
        self._counted: dict[int, MinuteCounts] = {}
        self._minutes: set[tuple[str, int]] = set()  # (area, minute ms) already counted: a retried write

    def known(self, minute_ms: int, counts: MinuteCounts) -> None:
        """``counts`` of ``minute_ms`` are in the store already (read back, not written by this run)."""
        self._counted.setdefault(minute_ms, _copy(counts))

    def forget_before(self, minute_ms: int, *, keep: Callable[[int], bool] = lambda m: False) -> None:
        """Drop the memory of minutes before ``minute_ms`` except where ``keep(minute)``.

        Forget only minutes no later write can hold again without reading their stored row
        first (:meth:`known`), else a rewrite would be counted in full.
        """
        for m in [m for m in self._counted if m < minute_ms and not keep(m)]:
            del self._counted[m]
        self._minutes = {k for k in self._minutes if k[1] >= minute_ms}

    def stored(self, minutes: pd.DataFrame | None, stats: pd.DataFrame | None) -> None:
        """Count the rows of one successful write."""
        from service import metrics

        if minutes is not None and not minutes.empty:
            keys = zip(minutes["area"].astype(str), pd.DatetimeIndex(minutes["minute"]).as_unit("ms").asi8.tolist(),
                       strict=True)
            new = [k for k in keys if k not in self._minutes]
            self._minutes.update(new)
            for area, n in pd.Series([a for a, _ in new], dtype=object).value_counts().items():
                metrics.minute_computed(str(area), int(n))
        if stats is None or stats.empty:
            return
        messages = positions = 0
        rejects: dict[str, int] = {}
        warnings: dict[str, int] = {}
        for row in stats.to_dict(orient="records"):
            m = int(pd.Timestamp(row["minute"]).value // 1_000_000)
            now = MinuteCounts.from_row(row)
            before = self._counted.get(m, MinuteCounts())
            messages += now.messages - before.messages
            positions += now.positions - before.positions
            for k, v in (now.rejects - before.rejects).items():
                rejects[k] = rejects.get(k, 0) + v
            if now.late > before.late:
                rejects["late"] = rejects.get("late", 0) + now.late - before.late
            for k, v in (now.warnings - before.warnings).items():
                warnings[k] = warnings.get(k, 0) + v
            self._counted[m] = now
        metrics.ingest_counted(self.source, messages=max(messages, 0), positions=max(positions, 0),
                               rejects=rejects, warnings=warnings)


def _copy(c: MinuteCounts) -> MinuteCounts:
    out = MinuteCounts()
    out.add(c)
    return out




# --------------------------------------------------------------------------- input files


NMEA_STARTS = ("!", "$", "\\")


def input_kind(path: Path, mapping: dict[str, str] | None = None) -> str | None:
    """``"nmea"``, ``"export"`` or ``None`` (neither), from the file name and its first data line.

    An export is a Parquet file, or a CSV whose header is a known format or holds the mapped columns.
    """
    name = path.name.lower()
    if name.endswith(".parquet"):
        return "export"
    try:
        for line in iter_lines(path):
            text = line.strip()
            if not text or text.startswith("#") and not text.startswith("# Timestamp"):
                continue  # blank lines and comments (a DMA export's header starts with "# Timestamp")
            head = text.split(" ", 1)
            if text.startswith(NMEA_STARTS) or (len(head) == 2 and head[1].lstrip().startswith(NMEA_STARTS)):
                return "nmea"
            header = [h.strip().strip('"') for h in text.split(",")]
            if detect_format(header) is not None or (mapping and set(mapping.values()) <= set(header)):
                return "export"
            return None
    except (SourceError, UnicodeDecodeError, OSError):
        return None
    return "nmea"


def export_mapping(settings: Settings) -> dict[str, str]:
    """The ``[ingest.columns]`` mapping of generic exports (empty: none configured)."""
    return {k: v for k, v in settings.ingest.columns.model_dump().items() if v}
