"""The store: one interface, two backends written together.

:class:`Store` writes every per-minute result (and per-ship detail) to a
Parquet dataset under ``<data_dir>/parquet`` (:mod:`service.store.parquet`)
and to the SQL tables of :mod:`service.store.schema` (:mod:`service.store.sql`;
SQLite by default, PostgreSQL by URL). Ingest counters and run checkpoints
live in SQL only.

The read side is :class:`service.store.read.Reader`: the named queries of the
API, the reports and the metrics. Writer and readers of one database share
the process's one engine on it (:func:`service.store.engines.engine_for`).

Writes are idempotent upserts by key: writing the same rows again gives the
same rows, and a later write of a key replaces the earlier one, in both
backends. Parquet is written first, then SQL in one transaction, so whatever
the API reads from SQL is also in Parquet; a crash between the two is
repaired by writing the same input again.

Per-ship rows are the bulk of the store (tens of millions a year): Parquet
keeps all of them, SQL only the last ``sql_ships_days`` days of each area
(``store.sql_ships_days``; older rows are deleted in the write transaction,
see :mod:`service.store.sql`). :meth:`Store.read_ships` (and the API's
:class:`~service.store.read.Reader`) read the part of a range older than
what SQL holds from Parquet, so the answers are the same with any window.
A Parquet ships day older than the window that cannot be read is rebuilt
from the new rows only (SQL no longer holds it): write that day again from
its input (``deci backfill``) to restore it.

Storage faults (disk full, a read-only or unwritable folder, a locked or
unreachable database, I/O errors) leave every method as one
:class:`~ingest.errors.StoreError` whose ``kind`` names the fault and whose
message says how to fix it (:mod:`service.store.faults`). A Parquet day file
that cannot be read (someone else's, truncated, another schema) is kept aside
and the day rebuilt from its SQL rows on the next write of that day
(:mod:`service.store.parquet`).

>>> from service.store import Store                              # doctest: +SKIP
>>> with Store.open(data_dir="var", database_url="sqlite:///var/deci.sqlite",
...                 area_timezones={"messina": "Europe/Rome"}) as store:
...     store.write(minutes_frame, ships_frame)
...     store.read_minutes("messina", start, end)
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from datetime import datetime
from typing import TYPE_CHECKING, Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import pandas as pd

from ingest.errors import ConfigError, InputError, StoreError
from service.settings import redact_url
from service.store.faults import guard
from service.store.parquet import ParquetStore
from service.store.schema import (
    MINUTE_COLUMNS,
    MINUTE_INPUT_COLUMNS,
    SCHEMA_VERSION,
    SHIP_COLUMNS,
    STATS_COLUMNS,
    TIMEZONES_KEY,
    utc_timestamp,
)
from service.store.sql import SqlStore

if TYPE_CHECKING:
    from service.risk.alerts import AlertEvent, Episode
    from service.settings import Settings
    from service.store.alerts import SqlOutbox

__all__ = ["SCHEMA_VERSION", "TIMEZONES_KEY", "Store", "StoreError", "local_time_columns", "open_store"]

Source = Literal["sql", "parquet"]


class Store:
    """Parquet dataset and SQL database behind one interface (see the module docstring).

    Use :meth:`Store.open` or :func:`open_store`; close with :meth:`close` or
    a ``with`` block.
    """

    def __init__(
        self,
        parquet: ParquetStore,
        sql: SqlStore,
        *,
        write_ships: bool,
        area_timezones: dict[str, str],
    ) -> None:
        self.parquet = parquet
        self.sql = sql
        self.write_ships = write_ships
        self.area_timezones = dict(area_timezones)
        if parquet.recover is None:
            parquet.recover = self._sql_day_rows

    @classmethod
    def open(
        cls,
        *,
        data_dir: str | os.PathLike[str],
        database_url: str,
        write_ships: bool = True,
        area_timezones: dict[str, str],
        create: bool = True,
        busy_timeout_s: float = 60.0,
        sql_ships_days: float | None = None,
    ) -> Store:
        """Open (and, with ``create``, make) both backends.

        Parameters
        ----------
        data_dir : path-like
            The data folder; the Parquet dataset is ``<data_dir>/parquet``.
        database_url : str
            SQLAlchemy URL (``sqlite:///...`` or ``postgresql+psycopg://...``).
        write_ships : bool
            Store the per-ship rows given to :meth:`write` (else they are ignored).
        area_timezones : dict
            ``{area: IANA time zone}`` of every area that will be written; the
            local month, date and hour of each minute are derived from it.
        create : bool
            Create a missing dataset or database.
        busy_timeout_s : float
            How long a write waits for another connection's lock (``store.busy_timeout_s``).
        sql_ships_days : float, optional
            Days of per-ship rows SQL keeps back from each area's newest (``store.sql_ships_days``;
            0: none, read from Parquet only); ``None`` (the default here) keeps them all.

        Raises
        ------
        ConfigError
            A time zone is unknown, the URL is unsupported, or a backend holds
            another schema version (the message says what to do).
        StoreError
            The data folder or the database cannot be reached, created or written.
        """
        for area, tz in area_timezones.items():
            try:
                ZoneInfo(tz)
            except (ZoneInfoNotFoundError, ValueError):
                raise ConfigError(
                    f"area {area!r}: unknown time zone {tz!r}; use an IANA name such as 'Europe/Rome'"
                ) from None
        root = os.path.join(os.fspath(data_dir), "parquet")
        with guard("opening the Parquet dataset", root):
            parquet = ParquetStore(root, create=create)
        with guard("opening the database", redact_url(database_url)):  # messages never carry the password
            sql = SqlStore(database_url, create=create, busy_timeout_s=busy_timeout_s, ships_days=sql_ships_days)
        store = cls(parquet, sql, write_ships=write_ships, area_timezones=area_timezones)
        try:
            with store._sql_guard("reading the store's time zones"):
                store._check_timezones()
        except (ConfigError, StoreError):
            sql.close()
            raise
        return store

    def _sql_guard(self, what: str) -> AbstractContextManager[None]:
        return guard(what, self.sql.safe_url)

    def _sql_day_rows(self, table: str, area: str, start: pd.Timestamp, end: pd.Timestamp) -> pd.DataFrame:
        """The SQL rows of one area's day: what rebuilds an unreadable Parquet day file."""
        with self._sql_guard(f"reading {table} of {area} to rebuild a Parquet day"):
            return self.sql.read(table, where={"area": area}, start=start, end=end)

    def _check_timezones(self) -> None:
        recorded = json.loads(self.sql.get_meta(TIMEZONES_KEY) or "{}")
        check_area_timezones(recorded, self.area_timezones)
        self._recorded_timezones = recorded

    def _record_timezones(self, areas: set[str]) -> None:
        new = {a: self.area_timezones[a] for a in areas if a not in self._recorded_timezones}
        if new:
            self._recorded_timezones = {**self._recorded_timezones, **new}
            self.sql.set_meta(TIMEZONES_KEY, json.dumps(self._recorded_timezones, sort_keys=True))

    # ------------------------------------------------------------------ writes

    def write(
        self,
        minutes: pd.DataFrame,
        ships: pd.DataFrame | None = None,
        stats: pd.DataFrame | None = None,
    ) -> None:
        """Upsert per-minute results, per-ship rows and ingest counters.

        Parameters
        ----------
        minutes : DataFrame
            ``MINUTE_INPUT_COLUMNS``: area, minute (``datetime64[ns, UTC]``),
            deci, ln_deci, n_ships, n_moving, coord_mode. The store adds
            local_month, local_date and local_hour from the area's time zone.
        ships : DataFrame, optional
            ``SHIP_COLUMNS`` (the snapshot columns plus k, entropy, deci);
            ignored when the store was opened with ``write_ships=False``.
        stats : DataFrame, optional
            ``STATS_COLUMNS``; ``rejects_json`` and ``warnings_json`` may hold dicts (stored
            as JSON); without ``warnings_json`` the rows have no field warnings (``{}``).

        Raises
        ------
        InputError
            A column is missing or of the wrong kind, an area has no
            configured time zone, or a column that must be known holds NaN.
            Nothing is written then.
        StoreError
            A storage fault (``kind``: disk_full, read_only, permission, locked, ...).
            Some Parquet day files may hold the rows, SQL does not: writing the same
            rows again once the fault is fixed completes the write.
        """
        minute_rows = self._prepare_minutes(minutes)
        if ships is not None:
            _check_area_names(ships, "ships")
        ship_rows = (
            _conform(ships, SHIP_COLUMNS, "ships")
            if ships is not None and self.write_ships
            else None
        )
        stat_rows = _prepare_stats(stats) if stats is not None else None
        frames = {"minutes": minute_rows, "ships": ship_rows, "ingest_stats": stat_rows}
        self.sql.validate(frames)  # before either backend writes anything
        for frame, name in ((minute_rows, "minutes"), (ship_rows, "ships")):
            if frame is not None and not frame.empty:
                with guard(f"writing {name} to Parquet", self.parquet.root):
                    self.parquet.write(name, frame)
        try:
            with self._sql_guard("writing to the database"):
                self.sql.write(frames, checked=True)
                self._record_timezones(set(minute_rows["area"].unique()))
        except StoreError:
            self.sql.reset()
            raise

    def _prepare_minutes(self, minutes: pd.DataFrame) -> pd.DataFrame:
        _check_area_names(minutes, "minutes")
        frame = _conform(minutes, MINUTE_INPUT_COLUMNS, "minutes")
        unknown = sorted(set(frame["area"].unique()) - set(self.area_timezones))
        if unknown:
            raise InputError(
                f"minutes.area: no time zone configured for {', '.join(map(str, unknown))}; "
                "add the area to [[areas]] in the config (or to area_timezones)",
                details={"areas": unknown},
            )
        local = local_time_columns(frame["area"], frame["minute"], self.area_timezones)
        return pd.concat([frame, local], axis=1)

    def expect_until(self, minute: datetime | None) -> None:
        """Announce the newest minute the coming writes reach (a backfill's last), ``None`` to forget it:
        per-ship rows older than the SQL window before it are then written to Parquet only
        (:meth:`service.store.sql.SqlStore.expect_until`)."""
        self.sql.expect_until(minute)

    # ------------------------------------------------------------------ reads

    def read_minutes(
        self,
        area: str,
        start: datetime | None = None,
        end: datetime | None = None,
        source: Source = "sql",
    ) -> pd.DataFrame:
        """Per-minute rows of ``area`` with ``start <= minute < end``, sorted by minute (``MINUTE_COLUMNS``)."""
        if source == "parquet":
            with guard("reading minutes from Parquet", self.parquet.root):
                return self.parquet.read("minutes", area, start, end)
        with self._sql_guard("reading minutes"):
            return self.sql.read("minutes", where={"area": area}, start=start, end=end)

    def read_ships(
        self,
        area: str,
        minute: datetime | None = None,
        *,
        start: datetime | None = None,
        end: datetime | None = None,
        source: Source = "sql",
    ) -> pd.DataFrame:
        """Per-ship rows of one minute (or of ``start <= minute < end``), sorted by (minute, mmsi).

        ``source="sql"`` reads SQL and, for the part of the range older than the oldest ship
        minute SQL holds of the area (its window, ``sql_ships_days``), Parquet: the same rows
        as ``source="parquet"`` whatever the window.
        """
        if minute is not None:
            start = utc_timestamp(minute)
            end = start + pd.Timedelta(microseconds=1)
        if source == "parquet":
            with guard("reading ships from Parquet", self.parquet.root):
                return self.parquet.read("ships", area, start, end)
        with self._sql_guard("reading ships"):
            first, recent = self.sql.read_recent_ships(area, start, end)
        if first is not None and start is not None and utc_timestamp(start) >= first:
            return recent
        hi = end if first is None or (end is not None and utc_timestamp(end) <= first) else first
        with guard("reading older ships from Parquet", self.parquet.root):
            older = self.parquet.read("ships", area, start, hi)
        if recent.empty:
            return older
        return pd.concat([older, recent], ignore_index=True) if not older.empty else recent

    def read_stats(
        self,
        source_name: str | None = None,
        start: datetime | None = None,
        end: datetime | None = None,
    ) -> pd.DataFrame:
        """Ingest counters (of one input when ``source_name`` is given), sorted by (source, minute)."""
        where = {"source": source_name} if source_name is not None else None
        with self._sql_guard("reading ingest counters"):
            return self.sql.read("ingest_stats", where=where, start=start, end=end)

    # ------------------------------------------------------------------ checkpoints

    def get_checkpoint(self, run_id: str, area: str) -> tuple[datetime | None, dict[str, Any]]:
        """The last checkpoint (UTC) and state of a run in an area; ``(None, {})`` when it never ran."""
        with self._sql_guard("reading a checkpoint"):
            return self.sql.get_checkpoint(run_id, area)

    def set_checkpoint(
        self, run_id: str, kind: str, area: str, checkpoint: datetime | None, state: dict[str, Any]
    ) -> None:
        """Record how far a run got (``kind``: ``backfill`` or ``live``); ``state`` is stored as JSON."""
        if kind not in ("backfill", "live"):
            raise InputError(f"kind: {kind!r} is not a run kind; use 'backfill' or 'live'")
        try:
            with self._sql_guard("writing a checkpoint"):
                self.sql.set_checkpoint(run_id, kind, area, checkpoint, state)
        except StoreError:
            self.sql.reset()
            raise

    # ------------------------------------------------------------------ alerts

    def record_alert_changes(
        self,
        episodes: Sequence[Episode],
        events: Sequence[AlertEvent],
        outbox_rows: Sequence[tuple[str, str, bytes]],
        state_json: str | Mapping[str, Any],
    ) -> None:
        """Upsert ``alerts``, add ``alert_events`` and ``webhook_outbox`` rows (duplicates skipped) and
        save the alert state, in one transaction (:meth:`service.store.alerts.AlertStore.record_alert_changes`)."""
        try:
            with self._sql_guard("writing alerts"):
                self.sql.alerts.record_alert_changes(episodes, events, outbox_rows, state_json)
        except StoreError:
            self.sql.reset()
            raise

    def alert_state(self) -> dict[str, Any] | None:
        """The saved alert engine state, ``None`` when none was saved."""
        with self._sql_guard("reading the alert state"):
            return self.sql.alerts.alert_state()

    def open_alerts(self, area: str | None = None) -> list[Episode]:
        """The stored open alert episodes (of ``area`` when given)."""
        with self._sql_guard("reading open alerts"):
            return self.sql.alerts.open_alerts(area)

    def latest_alerts(self) -> list[Episode]:
        """The latest stored episode of every area and rule, and every open one."""
        with self._sql_guard("reading alerts"):
            return self.sql.alerts.latest_alerts()

    def newest_minute_ms(self, area: str, before_ms: int | None = None) -> int | None:
        """The newest stored minute of ``area`` (before ``before_ms`` when given; epoch ms), ``None`` when none."""
        with self._sql_guard("reading the newest minute"):
            return self.sql.alerts.newest_minute_ms(area, before_ms)

    def outbox(self) -> SqlOutbox:
        """The webhook outbox (thread-safe; its calls raise the driver's errors, which the deliverer counts)."""
        return self.sql.outbox()

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        self.sql.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_area_timezones(recorded: dict[str, str], configured: dict[str, str]) -> None:
    """Refuse a store whose minutes were binned in another time zone than the config now gives.

    The local month, date and hour of every minute are stored when it is written; serving them
    under a changed ``timezone`` would label old bins with the new zone.

    Raises
    ------
    ConfigError
        Naming the first changed area and the two ways out.
    """
    changed = {a: (recorded[a], tz) for a, tz in configured.items() if a in recorded and recorded[a] != tz}
    if changed:
        area, (old, new) = sorted(changed.items())[0]
        raise ConfigError(
            f"area {area!r}: its stored minutes are binned in time zone {old!r}, the config now says {new!r}; "
            f"set timezone = {old!r} again, or compute the area into a new database (deci backfill)",
            details={"areas": sorted(changed)},
        )


def open_store(settings: Settings, *, create: bool = True) -> Store:
    """:meth:`Store.open` from a :class:`service.settings.Settings` (``[store]`` and ``[[areas]]``)."""
    return Store.open(
        data_dir=settings.data_dir,
        database_url=settings.store.database_url,
        write_ships=settings.store.write_ships,
        area_timezones={a.name: a.timezone for a in settings.areas},
        create=create,
        busy_timeout_s=settings.store.busy_timeout_s,
        sql_ships_days=settings.store.sql_ships_days,
    )


def local_time_columns(
    area: pd.Series, minute: pd.Series, area_timezones: dict[str, str]
) -> pd.DataFrame:
    """``local_month`` (YYYY-MM), ``local_date`` (YYYY-MM-DD) and ``local_hour`` (0-23) of each minute.

    Parameters
    ----------
    area : Series of str
        Area of each row; every one must be a key of ``area_timezones``.
    minute : Series of datetime64[ns, UTC]
        Start of each minute.
    area_timezones : dict
        ``{area: IANA time zone}``.

    Returns
    -------
    DataFrame
        Three columns aligned with the inputs' index. Strings are built once
        per distinct local date, not per row.
    """
    n = len(minute)
    ymd = np.zeros(n, dtype=np.int64)
    hour = np.zeros(n, dtype=np.int64)
    area_values = area.to_numpy(dtype=object)
    utc = pd.DatetimeIndex(minute.astype("datetime64[ns, UTC]"))
    for name in pd.unique(area_values):
        rows = np.flatnonzero(area_values == name)
        local = utc[rows].tz_convert(area_timezones[name])
        ymd[rows] = (
            local.year.to_numpy() * 10_000 + local.month.to_numpy() * 100 + local.day.to_numpy()
        )
        hour[rows] = local.hour.to_numpy()
    codes, uniques = pd.factorize(ymd)
    dates = np.array(
        [f"{d // 10_000:04d}-{d // 100 % 100:02d}-{d % 100:02d}" for d in uniques], dtype=object
    )
    local_date = dates[codes] if n else np.array([], dtype=object)
    months = np.array([d[:7] for d in dates], dtype=object)
    local_month = months[codes] if n else np.array([], dtype=object)
    return pd.DataFrame(
        {"local_month": local_month, "local_date": local_date, "local_hour": hour},
        index=minute.index,
    ).astype(
        {"local_month": object, "local_date": object, "local_hour": MINUTE_COLUMNS["local_hour"]}
    )


AREA_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]*$")
"""An area name (as in the settings): it names a folder of the Parquet dataset."""


def _check_area_names(frame: pd.DataFrame, name: str) -> None:
    if "area" not in frame.columns:
        raise InputError(f"{name}: missing column area; give every column of {name}")
    bad = sorted(
        {
            str(a)
            for a in pd.unique(frame["area"])
            if not (isinstance(a, str) and AREA_NAME.match(a))
        }
    )
    if bad:
        raise InputError(
            f"{name}.area: invalid area name(s) {', '.join(map(repr, bad))}; "
            "use lower-case letters, digits, '_' and '-' (as in [[areas]] name)",
            details={"areas": bad},
        )


def _conform(frame: pd.DataFrame, columns: dict[str, str], name: str) -> pd.DataFrame:
    """Select and cast ``columns``; InputError names what is missing or uncastable."""
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise InputError(
            f"{name}: missing columns {', '.join(missing)}; give every column of {name}"
        )
    out = {}
    for col, dtype in columns.items():
        values = frame[col]
        if str(values.dtype) == dtype:  # already as stored (the pipeline's frames): nothing to check or cast
            if dtype != "object" or not values.isna().any():
                out[col] = values
                continue
        try:
            if dtype.startswith("datetime64"):
                if not isinstance(values.dtype, pd.DatetimeTZDtype):
                    raise TypeError("naive or non-datetime values")
                out[col] = values.dt.tz_convert("UTC").astype(dtype)
            elif dtype == "int64":
                if values.isna().any() or not (
                    pd.api.types.is_integer_dtype(values) or pd.api.types.is_bool_dtype(values)
                ):
                    raise TypeError(f"{values.dtype} with nulls or fractions")
                out[col] = values.astype(np.int64)
            elif dtype == "float64":
                out[col] = values.astype(np.float64)
            else:
                out[col] = values.astype(object).where(values.notna(), None)
        except (TypeError, ValueError) as exc:
            raise InputError(
                f"{name}.{col}: cannot be stored as {dtype} ({exc}); fix the producer"
            ) from None
    return pd.DataFrame(out).reset_index(drop=True)


def _prepare_stats(stats: pd.DataFrame) -> pd.DataFrame:
    frame = stats.copy()
    if "warnings_json" not in frame.columns:  # a producer that checks no fields: no field warnings
        frame["warnings_json"] = "{}"
    for name in ("rejects_json", "warnings_json"):
        if name in frame.columns:
            frame[name] = [
                v if isinstance(v, str) else json.dumps(v or {}, sort_keys=True)
                for v in frame[name]
            ]
    return _conform(frame, STATS_COLUMNS, "stats")
