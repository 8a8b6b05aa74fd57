"""The write side of the alert tables, and the webhook outbox over SQL.

:class:`AlertStore` writes what one evaluation of the alert state machine
(:mod:`service.risk.alerts`) changed, in **one** transaction
(:meth:`AlertStore.record_alert_changes`):

* ``alerts``: each changed episode upserted by its id (the id is derived from
  the episode, so the same episode has the same row in every run);
* ``alert_events``: each state change inserted, a duplicate ``event_id`` (a
  replay after a restart) ignored, so no change is ever stored twice;
* ``webhook_outbox``: each message inserted, a duplicate ``(event_id, url)``
  ignored;
* ``deci_meta[ALERT_STATE_KEY]``: the engine's state as of the last evaluated
  minute (and ``deci_meta.writes`` moves when an alert or event was written,
  as for every write readers must see).

So the stored alerts, their events, the messages to deliver and the state
that continues them always agree: a crash leaves all of one evaluation or
none of it. It also reads back what the risk monitor needs at start (the saved
state, the open and latest episodes, the newest stored minute of an area).

:class:`SqlOutbox` is the :class:`service.risk.webhooks.Outbox` of the
deliverer thread over ``webhook_outbox``. Both go through the process's one
engine on the database (:func:`service.store.engines.engine_for`, shared by
the store's writer and readers; its pool is thread-safe): each call takes a
connection of its own, writes take the write lock up front (``BEGIN
IMMEDIATE`` on SQLite).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import pandas as pd
from sqlalchemy import BigInteger, Connection, Engine, Text, and_, cast, func, select, update
from sqlalchemy.dialects import postgresql, sqlite

from service.risk.alerts import AlertEvent, Episode
from service.risk.webhooks import OutboxMessage
from service.store import schema

__all__ = ["AlertStore", "OutboxRow", "SqlOutbox", "episode_of_row"]

OutboxRow = tuple[str, str, bytes]
"""``(event_id, url, body)`` of one message (:func:`service.risk.webhooks.outbox_messages`)."""


def _ts(minute_ms: int | None) -> datetime | None:
    if minute_ms is None:
        return None
    ts: datetime = pd.Timestamp(int(minute_ms), unit="ms", tz="UTC").to_pydatetime()
    return ts


def _ms(value: datetime | None) -> int | None:
    if value is None:
        return None
    return int(schema.utc_timestamp(value).value // 1_000_000)


def episode_of_row(row: Any) -> Episode:
    """An ``alerts`` row (with the table's column names) as an :class:`Episode`."""
    opened = _ms(row.opened_minute)
    peak = _ms(row.peak_minute)
    assert opened is not None and peak is not None  # not null in the table
    return Episode(
        area=row.area,
        rule=row.rule,
        state=row.state,
        opened_minute_ms=opened,
        closed_minute_ms=_ms(row.closed_minute),
        peak_minute_ms=peak,
        peak_ln_deci=float(row.peak_ln_deci),
        peak_percentile=None if row.peak_percentile is None else float(row.peak_percentile),
        top=tuple(dict(t) for t in json.loads(row.top)),
    )


def _json(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"), sort_keys=True)


class _Writes:
    """The dialect's ``INSERT`` and a connection that takes the write lock at once."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.dialect = engine.dialect.name
        self.insert = sqlite.insert if self.dialect == "sqlite" else postgresql.insert

    def writer(self) -> Connection:
        return self.engine.connect().execution_options(sqlite_begin="IMMEDIATE")


class AlertStore:
    """The alert tables of one database (see the module docstring).

    Parameters
    ----------
    engine : sqlalchemy.Engine
        The store's engine (``SqlStore.engine``); it stays its owner's.
    """

    def __init__(self, engine: Engine) -> None:
        self._w = _Writes(engine)
        self.engine = engine
        t = schema.alerts
        ins = self._w.insert(t)
        self._upsert_alert = ins.on_conflict_do_update(
            index_elements=["id"],
            set_={c.name: ins.excluded[c.name] for c in t.columns if c.name != "id"},
        )
        self._insert_event = self._w.insert(schema.alert_events).on_conflict_do_nothing(index_elements=["event_id"])
        self._insert_message = self._w.insert(schema.webhook_outbox).on_conflict_do_nothing(
            index_elements=["event_id", "url"]
        )
        m = self._w.insert(schema.meta)
        self._set_state = m.on_conflict_do_update(index_elements=["key"], set_={"value": m.excluded.value})
        # as SqlStore.write does: readers (the API's cache) see that the store changed
        bump = self._w.insert(schema.meta).values(key=schema.WRITES_KEY, value="1")
        self._bump_writes = bump.on_conflict_do_update(
            index_elements=["key"],
            set_={"value": cast(cast(schema.meta.c.value, BigInteger) + 1, Text)},
        )

    # ------------------------------------------------------------------ writes

    def record_alert_changes(
        self,
        episodes: Sequence[Episode],
        events: Sequence[AlertEvent],
        outbox_rows: Sequence[OutboxRow],
        state_json: str | Mapping[str, Any],
        *,
        now_s: float | None = None,
    ) -> None:
        """Write one evaluation's changes in one transaction (module docstring).

        Parameters
        ----------
        episodes : sequence of Episode
            Episodes as they are now (a later one with the same id wins).
        events : sequence of AlertEvent
            State changes in order (their ``seq`` follows it); a change whose
            ``id`` is already stored is skipped.
        outbox_rows : sequence of (event_id, url, body)
            Messages to deliver, in order; one already queued for the same
            ``(event_id, url)`` is skipped.
        state_json : str or mapping
            The engine's state (:meth:`service.risk.alerts.AlertEngine.state`),
            stored as ``deci_meta[ALERT_STATE_KEY]``.
        now_s : float, optional
            Unix seconds of the write (``updated_at``, ``created_at``, first attempt).
        """
        now = time.time() if now_s is None else float(now_s)
        stamp = datetime.fromtimestamp(now, tz=UTC)
        latest: dict[str, Episode] = {}
        for ep in episodes:
            latest[ep.id] = ep
        alert_rows: list[dict[str, Any]] = [
            {
                "id": ep.id,
                "area": ep.area,
                "rule": ep.rule,
                "state": ep.state,
                "opened_minute": _ts(ep.opened_minute_ms),
                "closed_minute": _ts(ep.closed_minute_ms),
                "peak_minute": _ts(ep.peak_minute_ms),
                "peak_ln_deci": float(ep.peak_ln_deci),
                "peak_percentile": ep.peak_percentile,
                "top": _json([dict(t) for t in ep.top]),
                "updated_at": stamp,
            }
            for ep in latest.values()
        ]
        event_rows: list[dict[str, Any]] = [
            {
                "event_id": ev.id,
                "alert_id": ev.episode.id,
                "area": ev.episode.area,
                "type": ev.type,
                "minute": _ts(ev.minute_ms),
                "data": _json(ev.episode.as_dict()),
                "created_at": stamp,
            }
            for ev in events
        ]
        message_rows: list[dict[str, Any]] = [
            {
                "event_id": msg_id,
                "url": url,
                "body": body.decode("utf-8") if isinstance(body, bytes | bytearray) else str(body),
                "state": "pending",
                "attempts": 0,
                "next_attempt_s": now,
                "last_error": None,
                "created_at": stamp,
                "delivered_at": None,
            }
            for msg_id, url, body in outbox_rows
        ]
        state = state_json if isinstance(state_json, str) else _json(state_json)
        with self._w.writer() as conn, conn.begin():
            if alert_rows:
                conn.execute(self._upsert_alert, alert_rows)
            # one statement per row keeps the order of seq the order of the changes
            for row in event_rows:
                conn.execute(self._insert_event, row)
            for row in message_rows:
                conn.execute(self._insert_message, row)
            conn.execute(self._set_state, {"key": schema.ALERT_STATE_KEY, "value": state})
            if alert_rows or event_rows:
                conn.execute(self._bump_writes)

    # ------------------------------------------------------------------ reads

    def alert_state(self) -> dict[str, Any] | None:
        """The saved engine state (``deci_meta[ALERT_STATE_KEY]``), ``None`` when none was saved."""
        with self.engine.connect() as conn:
            value = conn.execute(
                select(schema.meta.c.value).where(schema.meta.c.key == schema.ALERT_STATE_KEY)
            ).scalar_one_or_none()
        if value is None:
            return None
        state: dict[str, Any] = json.loads(value)
        return state

    def open_alerts(self, area: str | None = None) -> list[Episode]:
        """The open episodes (of ``area`` when given), by area, rule and opening minute."""
        t = schema.alerts
        stmt = select(t).where(t.c.state == "open")
        if area is not None:
            stmt = stmt.where(t.c.area == area)
        stmt = stmt.order_by(t.c.area, t.c.rule, t.c.opened_minute)
        with self.engine.connect() as conn:
            return [episode_of_row(r) for r in conn.execute(stmt)]

    def latest_alerts(self) -> list[Episode]:
        """The latest episode (by opening minute) of every area and rule, open or closed, and every open one."""
        t = schema.alerts
        last = (
            select(t.c.area, t.c.rule, func.max(t.c.opened_minute).label("opened"))
            .group_by(t.c.area, t.c.rule)
            .subquery()
        )
        stmt = (
            select(t)
            .join(last, and_(t.c.area == last.c.area, t.c.rule == last.c.rule, t.c.opened_minute == last.c.opened))
            .union(select(t).where(t.c.state == "open"))
        )
        with self.engine.connect() as conn:
            rows = [episode_of_row(r) for r in conn.execute(stmt)]
        return sorted(rows, key=lambda e: (e.area, e.rule, e.opened_minute_ms))

    def newest_minute_ms(self, area: str, before_ms: int | None = None) -> int | None:
        """The newest stored minute of ``area`` (before ``before_ms`` when given; epoch ms), ``None`` when none."""
        t = schema.minutes
        stmt = select(func.max(t.c.minute)).where(t.c.area == area)
        if before_ms is not None:
            stmt = stmt.where(t.c.minute < _ts(before_ms))
        with self.engine.connect() as conn:
            value = conn.execute(stmt).scalar_one_or_none()
        return _ms(value)


class SqlOutbox:
    """The webhook outbox over the ``webhook_outbox`` table (:class:`service.risk.webhooks.Outbox`).

    Safe to use from the deliverer's thread while another thread writes
    minutes and alerts: every call takes its own pooled connection.

    Parameters
    ----------
    engine : sqlalchemy.Engine
        The store's engine; it stays its owner's.
    """

    def __init__(self, engine: Engine) -> None:
        self._w = _Writes(engine)
        self.engine = engine

    def pending(self, limit: int) -> list[OutboxMessage]:
        """Messages neither delivered nor given up, oldest first."""
        t = schema.webhook_outbox
        stmt = (
            select(t.c.seq, t.c.event_id, t.c.url, t.c.body, t.c.attempts, t.c.next_attempt_s, t.c.created_at)
            .where(t.c.state == "pending")
            .order_by(t.c.seq)
            .limit(int(limit))
        )
        with self.engine.connect() as conn:
            rows = conn.execute(stmt).all()
        return [
            OutboxMessage(
                seq=int(r.seq),
                msg_id=r.event_id,
                url=r.url,
                body=r.body.encode("utf-8"),
                attempts=int(r.attempts),
                next_attempt_s=float(r.next_attempt_s),
                created_s=schema.utc_timestamp(r.created_at).timestamp(),
            )
            for r in rows
        ]

    def mark_delivered(self, seq: int, at_s: float) -> None:
        t = schema.webhook_outbox
        stmt = (
            update(t)
            .where(t.c.seq == int(seq))
            .values(state="delivered", delivered_at=datetime.fromtimestamp(at_s, tz=UTC))
        )
        with self._w.writer() as conn, conn.begin():
            conn.execute(stmt)

    def mark_failed(self, seq: int, attempts: int, next_attempt_s: float | None, error: str) -> None:
        """Record a failed attempt; ``next_attempt_s`` ``None``: given up (state ``failed``)."""
        t = schema.webhook_outbox
        values: dict[str, Any] = {"attempts": int(attempts), "last_error": error[:2000]}
        if next_attempt_s is None:
            values["state"] = "failed"
        else:
            values["next_attempt_s"] = float(next_attempt_s)
        with self._w.writer() as conn, conn.begin():
            conn.execute(update(t).where(t.c.seq == int(seq)).values(**values))

    def counts(self) -> dict[str, int]:
        """Messages by state (``pending``, ``delivered``, ``failed``)."""
        t = schema.webhook_outbox
        with self.engine.connect() as conn:
            rows = conn.execute(select(t.c.state, func.count()).group_by(t.c.state)).all()
        out = {"pending": 0, "delivered": 0, "failed": 0}
        out.update({str(s): int(n) for s, n in rows})
        return out
