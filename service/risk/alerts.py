"""Alert rules and the episode state machine (issue: alerts of an area's minutes).

An **episode** of a rule and an area is a stretch of minutes at or above the
rule's threshold: a ``level`` (``"elevated"`` or ``"high"``: the minute's
level at or above it; ``"unknown"`` is below) or ``above_ln_deci`` (the
minute's ``ln_deci`` at or above the number).

Time model (the documented choice for gaps)
-------------------------------------------
Minutes are evaluated in time order, one per UTC minute. A minute that is not
stored counts as **below**: the store keeps no row for a minute with no ships,
and a minute with no ships counts as below. So:

* an episode **opens** after ``for_minutes`` consecutive minutes above (a
  missing minute breaks the run); its ``opened_minute`` is the first of them;
* it **closes** after ``clear_minutes`` consecutive minutes below, at the
  ``clear_minutes``-th of them: ``closed_minute = last above minute +
  clear_minutes``. A gap in the stored minutes longer than that closes the
  episode at that same minute, whether or not the minute is stored (found
  when the next stored minute is stepped, or by :meth:`AlertEngine.advance`);
* **cooldown**: after a close, minutes before ``closed_minute +
  cooldown_minutes`` do not count towards a new run, so a new episode of the
  same rule and area opens at the earliest at that minute;
* a **peak** event is emitted each time an open episode reaches a new highest
  ``ln_deci`` (strictly higher; the opening's own peak is part of the opened
  event);
* a minute at or before the last evaluated minute of the rule and area is
  ignored (a replay after a restart, an upsert): events are never duplicated.

Everything is pure and deterministic: the same minutes give the same events
whether they are stepped live one by one, by a backfill, or across a restart
(:meth:`AlertEngine.state` / :meth:`AlertEngine.load` carry the whole state as
JSON, to be written with the minute it follows).
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import pandas as pd

from ingest.errors import ConfigError
from ingest.units import MINUTE_MS

EventKind = Literal["opened", "peak", "closed"]

LEVEL_RANK: dict[str, int] = {"unknown": -1, "normal": 0, "elevated": 1, "high": 2}

STATE_VERSION = 1


def minute_iso(minute_ms: int | None) -> str | None:
    """``2026-01-10T23:30:00Z`` for an epoch-millisecond minute; ``None`` stays ``None``."""
    if minute_ms is None:
        return None
    return pd.Timestamp(minute_ms, unit="ms", tz="UTC").strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass(frozen=True)
class AlertRule:
    """One ``[[alerts.rules]]`` entry: exactly one of ``level`` and ``above_ln_deci``."""

    name: str
    area: str = "*"
    level: Literal["elevated", "high"] | None = None
    above_ln_deci: float | None = None
    for_minutes: int = 3
    clear_minutes: int = 10
    cooldown_minutes: int = 30

    def __post_init__(self) -> None:
        if (self.level is None) == (self.above_ln_deci is None):
            raise ConfigError(
                f"alert rule {self.name!r}: give exactly one of level = 'elevated'|'high' or above_ln_deci = NUMBER",
                details={"rule": self.name},
            )
        if self.level is not None and self.level not in ("elevated", "high"):
            raise ConfigError(f"alert rule {self.name!r}: level must be 'elevated' or 'high', not {self.level!r}")
        if self.for_minutes < 1 or self.clear_minutes < 1 or self.cooldown_minutes < 0:
            raise ConfigError(
                f"alert rule {self.name!r}: for_minutes and clear_minutes must be >= 1, cooldown_minutes >= 0"
            )

    def applies_to(self, area: str) -> bool:
        return self.area == "*" or self.area == area

    def is_above(self, minute: AlertMinute) -> bool:
        """Whether ``minute`` is at or above this rule's threshold (no ships: below)."""
        if minute.n_ships <= 0:
            return False
        if self.level is not None:
            return LEVEL_RANK.get(minute.level, -1) >= LEVEL_RANK[self.level]
        return minute.ln_deci >= float(self.above_ln_deci)  # type: ignore[arg-type]

    @classmethod
    def from_settings(cls, rule: Any) -> AlertRule:
        """From a ``service.settings.AlertRuleSettings``."""
        return cls(
            name=rule.name,
            area=rule.area,
            level=rule.level,
            above_ln_deci=rule.above_ln_deci,
            for_minutes=rule.for_minutes,
            clear_minutes=rule.clear_minutes,
            cooldown_minutes=rule.cooldown_minutes,
        )


@dataclass(frozen=True)
class AlertMinute:
    """What the state machine needs of one stored minute and its context."""

    minute_ms: int
    ln_deci: float
    n_ships: int
    level: str = "unknown"
    percentile: float | None = None
    top: Sequence[Mapping[str, Any]] = ()
    """The minute's top contributors (:meth:`service.risk.explain.Explanation.top`), JSON-able."""

    @classmethod
    def of(cls, minute_ms: int, ln_deci: float, n_ships: int, context: Any, top: Sequence[Mapping[str, Any]] = ()) -> AlertMinute:
        """From a stored minute and its :class:`service.risk.context.MinuteContext`."""
        return cls(int(minute_ms), float(ln_deci), int(n_ships), context.level, context.percentile, tuple(top))


@dataclass(frozen=True)
class Episode:
    """One alert episode (a row of the ``alerts`` table; ``id`` is the store's)."""

    area: str
    rule: str
    state: Literal["open", "closed"]
    opened_minute_ms: int
    closed_minute_ms: int | None
    peak_minute_ms: int
    peak_ln_deci: float
    peak_percentile: float | None
    top: tuple[Mapping[str, Any], ...] = ()

    @property
    def key(self) -> str:
        """Natural key ``area:rule:opened_minute`` (unique per episode: a unique index for the store)."""
        return f"{self.area}:{self.rule}:{minute_iso(self.opened_minute_ms)}"

    @property
    def id(self) -> str:
        """The stored alert's id: ``al_`` + hex of sha256 of :attr:`key` (the same in every run)."""
        return "al_" + hashlib.sha256(self.key.encode()).hexdigest()[:24]

    def as_dict(self) -> dict[str, Any]:
        """JSON-able alert (the webhook ``data`` and the API item)."""
        return {
            "id": self.id,
            "key": self.key,
            "area": self.area,
            "rule": self.rule,
            "state": self.state,
            "opened_minute": minute_iso(self.opened_minute_ms),
            "closed_minute": minute_iso(self.closed_minute_ms),
            "peak_minute": minute_iso(self.peak_minute_ms),
            "peak_ln_deci": self.peak_ln_deci,
            "peak_percentile": self.peak_percentile,
            "top": [dict(t) for t in self.top],
        }

    def to_json(self) -> dict[str, Any]:
        return {
            "area": self.area,
            "rule": self.rule,
            "state": self.state,
            "opened_minute_ms": self.opened_minute_ms,
            "closed_minute_ms": self.closed_minute_ms,
            "peak_minute_ms": self.peak_minute_ms,
            "peak_ln_deci": self.peak_ln_deci,
            "peak_percentile": self.peak_percentile,
            "top": [dict(t) for t in self.top],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Episode:
        return cls(
            area=data["area"],
            rule=data["rule"],
            state=data["state"],
            opened_minute_ms=int(data["opened_minute_ms"]),
            closed_minute_ms=None if data["closed_minute_ms"] is None else int(data["closed_minute_ms"]),
            peak_minute_ms=int(data["peak_minute_ms"]),
            peak_ln_deci=float(data["peak_ln_deci"]),
            peak_percentile=None if data["peak_percentile"] is None else float(data["peak_percentile"]),
            top=tuple(dict(t) for t in data["top"]),
        )


@dataclass(frozen=True)
class AlertEvent:
    """A state change of an episode: ``opened``, a new ``peak``, or ``closed``."""

    kind: EventKind
    minute_ms: int
    """The minute the change happened at (the opening, peak or closing minute)."""
    episode: Episode
    """The episode as it is after the change."""

    @property
    def type(self) -> str:
        """The webhook ``type``: ``alert.opened``, ``alert.peak`` or ``alert.closed``."""
        return f"alert.{self.kind}"

    @property
    def id(self) -> str:
        """One id per state change, the same on every run (the ``webhook-id``; replays dedupe on it)."""
        digest = hashlib.sha256(f"{self.episode.key}:{self.kind}:{self.minute_ms}".encode()).hexdigest()
        return f"msg_{digest[:32]}"

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "type": self.type, "minute": minute_iso(self.minute_ms), "alert": self.episode.as_dict()}


@dataclass
class _Track:
    """The state of one rule in one area (JSON-able through ``vars``)."""

    last_ms: int | None = None
    run_start_ms: int | None = None
    run_len: int = 0
    run_peak: dict[str, Any] | None = None  # peak of the pending run: minute_ms, ln_deci, percentile, top
    last_above_ms: int | None = None
    cooldown_until_ms: int | None = None
    episode: dict[str, Any] | None = None  # the open episode, Episode.to_json()


def _peak_of(minute: AlertMinute) -> dict[str, Any]:
    return {
        "minute_ms": minute.minute_ms,
        "ln_deci": minute.ln_deci,
        "percentile": minute.percentile,
        "top": [dict(t) for t in minute.top],
    }


class AlertEngine:
    """The episode state machine of every rule in every area (see the module docstring).

    Parameters
    ----------
    rules : sequence of AlertRule
        The configured rules (unique names).
    """

    def __init__(self, rules: Sequence[AlertRule]) -> None:
        names = [r.name for r in rules]
        if len(set(names)) != len(names):
            raise ConfigError("alert rule names must be unique", details={"rules": names})
        self.rules = tuple(rules)
        self._tracks: dict[tuple[str, str], _Track] = {}

    @classmethod
    def from_settings(cls, settings: Any) -> AlertEngine:
        return cls([AlertRule.from_settings(r) for r in settings.alerts.rules])

    # ------------------------------------------------------------------ stepping

    def _track(self, rule: AlertRule, area: str) -> _Track:
        return self._tracks.setdefault((rule.name, area), _Track())

    def step(self, area: str, minute: AlertMinute) -> list[AlertEvent]:
        """Evaluate one stored minute of ``area`` against every rule that applies to it.

        Returns the events in rule order (a gap's closing before the minute's own events).
        """
        events: list[AlertEvent] = []
        for rule in self.rules:
            if rule.applies_to(area):
                events.extend(self._step_rule(rule, area, minute))
        return events

    def advance(self, area: str, until_ms: int) -> list[AlertEvent]:
        """Minutes of ``area`` up to ``until_ms`` (inclusive) closed with nothing stored (no ships).

        The live worker may call it so an episode closes on time while an area
        is empty; a backfill reaches the same episodes without it (the next
        stored minute finds the gap). Only call it for minutes that are final:
        a minute at or before ``until_ms`` stepped later is ignored.
        """
        events: list[AlertEvent] = []
        for rule in self.rules:
            if not rule.applies_to(area):
                continue
            tr = self._track(rule, area)
            if tr.last_ms is not None and until_ms <= tr.last_ms:
                continue
            events.extend(self._gap(rule, area, tr, until_ms))
            tr.last_ms = until_ms
        return events

    def run(self, minutes: Iterable[tuple[str, AlertMinute]]) -> list[AlertEvent]:
        """:meth:`step` over ``(area, minute)`` pairs in order; all events."""
        out: list[AlertEvent] = []
        for area, minute in minutes:
            out.extend(self.step(area, minute))
        return out

    def _gap(self, rule: AlertRule, area: str, tr: _Track, last_missing_ms: int) -> list[AlertEvent]:
        """Minutes after ``tr.last_ms`` up to ``last_missing_ms`` are missing: they are below."""
        if tr.last_ms is None or last_missing_ms <= tr.last_ms:
            return []
        tr.run_start_ms, tr.run_len, tr.run_peak = None, 0, None
        if tr.episode is not None and tr.last_above_ms is not None:
            close_at = tr.last_above_ms + rule.clear_minutes * MINUTE_MS
            if close_at <= last_missing_ms:
                return [self._close(rule, tr, close_at)]
        return []

    def _close(self, rule: AlertRule, tr: _Track, close_at: int) -> AlertEvent:
        assert tr.episode is not None
        ep = replace(Episode.from_json(tr.episode), state="closed", closed_minute_ms=close_at)
        tr.episode = None
        tr.last_above_ms = None
        tr.cooldown_until_ms = close_at + rule.cooldown_minutes * MINUTE_MS
        return AlertEvent("closed", close_at, ep)

    def _step_rule(self, rule: AlertRule, area: str, minute: AlertMinute) -> list[AlertEvent]:
        tr = self._track(rule, area)
        m = int(minute.minute_ms)
        if tr.last_ms is not None and m <= tr.last_ms:
            return []
        events = self._gap(rule, area, tr, m - MINUTE_MS)
        above = rule.is_above(minute)
        if tr.episode is not None:
            if above:
                tr.last_above_ms = m
                if minute.ln_deci > tr.episode["peak_ln_deci"]:
                    tr.episode.update(
                        peak_minute_ms=m,
                        peak_ln_deci=float(minute.ln_deci),
                        peak_percentile=minute.percentile,
                        top=[dict(t) for t in minute.top],
                    )
                    events.append(AlertEvent("peak", m, Episode.from_json(tr.episode)))
            elif tr.last_above_ms is not None and m - tr.last_above_ms >= rule.clear_minutes * MINUTE_MS:
                events.append(self._close(rule, tr, m))
        elif above and (tr.cooldown_until_ms is None or m >= tr.cooldown_until_ms):
            if tr.run_len == 0:
                tr.run_start_ms = m
            tr.run_len += 1
            if tr.run_peak is None or minute.ln_deci > tr.run_peak["ln_deci"]:
                tr.run_peak = _peak_of(minute)
            if tr.run_len >= rule.for_minutes:
                peak = tr.run_peak
                assert tr.run_start_ms is not None
                ep = Episode(
                    area=area,
                    rule=rule.name,
                    state="open",
                    opened_minute_ms=tr.run_start_ms,
                    closed_minute_ms=None,
                    peak_minute_ms=int(peak["minute_ms"]),
                    peak_ln_deci=float(peak["ln_deci"]),
                    peak_percentile=peak["percentile"],
                    top=tuple(peak["top"]),
                )
                tr.episode = ep.to_json()
                tr.last_above_ms = m
                tr.run_start_ms, tr.run_len, tr.run_peak = None, 0, None
                events.append(AlertEvent("opened", m, ep))
        else:
            tr.run_start_ms, tr.run_len, tr.run_peak = None, 0, None
        tr.last_ms = m
        return events

    # ------------------------------------------------------------------ views and persistence

    def open_episodes(self) -> list[Episode]:
        """Every open episode, by rule then area (``deci_alerts_open{area,rule}``)."""
        return [
            Episode.from_json(tr.episode)
            for (_rule, _area), tr in sorted(self._tracks.items())
            if tr.episode is not None
        ]

    def state(self) -> dict[str, Any]:
        """The whole state as JSON-able data: write it with the minute it follows, :meth:`load` it back."""
        tracks = []
        for (rule, area), tr in sorted(self._tracks.items()):
            item = copy.deepcopy(vars(tr))
            item.update(rule=rule, area=area)
            tracks.append(item)
        return {"version": STATE_VERSION, "tracks": tracks}

    def load(self, state: Mapping[str, Any]) -> list[str]:
        """Restore :meth:`state` (replacing the current one).

        Returns the keys ``rule:area`` of tracks whose rule is no longer
        configured (dropped; an open episode of such a rule stays open in the
        store until the integrator closes it).
        """
        if state.get("version") != STATE_VERSION:
            raise ConfigError(
                f"alert state version {state.get('version')!r} is not {STATE_VERSION}: "
                "re-run the backfill of the last days to rebuild it",
                details={"version": state.get("version")},
            )
        known = {r.name for r in self.rules}
        self._tracks = {}
        dropped = []
        for item in state["tracks"]:
            data = dict(copy.deepcopy(item))
            rule, area = data.pop("rule"), data.pop("area")
            if rule not in known:
                dropped.append(f"{rule}:{area}")
                continue
            self._tracks[(rule, area)] = _Track(**data)
        return dropped

    def history_minutes(self) -> int:
        """How many minutes before the last evaluated one :meth:`rebuild` needs (the longest for/clear)."""
        return max([1, *(max(r.for_minutes, r.clear_minutes) for r in self.rules)])

    @classmethod
    def rebuild(
        cls,
        rules: Sequence[AlertRule],
        episodes: Iterable[Episode],
        recent: Mapping[str, Sequence[AlertMinute]],
        through_ms: Mapping[str, int],
    ) -> AlertEngine:
        """The state rebuilt from what the store holds, when no saved :meth:`state` is at hand.

        Parameters
        ----------
        rules : sequence of AlertRule
        episodes : iterable of Episode
            At least the latest episode (open or closed) of each rule and area
            (more are fine: the latest by ``opened_minute_ms`` is used).
        recent : mapping area -> sequence of AlertMinute
            The area's stored minutes after ``through_ms[area] -``
            :meth:`history_minutes` minutes, up to ``through_ms[area]``, with
            their levels (and tops).
        through_ms : mapping area -> int
            The last minute of each area already evaluated (its events stored).

        Returns
        -------
        AlertEngine
            Stepping the minutes after ``through_ms`` gives the events an
            engine that never stopped would give.
        """
        engine = cls(rules)
        latest: dict[tuple[str, str], Episode] = {}
        for item in episodes:
            key = (item.rule, item.area)
            if key not in latest or item.opened_minute_ms > latest[key].opened_minute_ms:
                latest[key] = item
        for area, last in through_ms.items():
            mins = sorted(recent.get(area, ()), key=lambda am: am.minute_ms)
            for rule in engine.rules:
                if not rule.applies_to(area):
                    continue
                tr = engine._track(rule, area)
                tr.last_ms = int(last)
                ep = latest.get((rule.name, area))
                if ep is not None and ep.state == "open":
                    tr.episode = ep.to_json()
                    above = [am.minute_ms for am in mins if am.minute_ms >= ep.opened_minute_ms and rule.is_above(am)]
                    tr.last_above_ms = max(above) if above else max(ep.opened_minute_ms, ep.peak_minute_ms)
                    continue
                if ep is not None and ep.closed_minute_ms is not None:
                    tr.cooldown_until_ms = ep.closed_minute_ms + rule.cooldown_minutes * MINUTE_MS
                # The pending run: the consecutive minutes above that end at the last minute.
                by_minute = {am.minute_ms: am for am in mins}
                run: list[AlertMinute] = []
                m = int(last)
                while m in by_minute and rule.is_above(by_minute[m]) and (
                    tr.cooldown_until_ms is None or m >= tr.cooldown_until_ms
                ) and (ep is None or ep.closed_minute_ms is None or m > ep.closed_minute_ms):
                    run.append(by_minute[m])
                    m -= MINUTE_MS
                if run:
                    run.reverse()
                    tr.run_start_ms, tr.run_len = run[0].minute_ms, len(run)
                    best = run[0]
                    for am in run[1:]:
                        if am.ln_deci > best.ln_deci:
                            best = am
                    tr.run_peak = _peak_of(best)
        return engine

    @classmethod
    def restored(cls, rules: Sequence[AlertRule], state: Mapping[str, Any] | None) -> AlertEngine:
        """A new engine with ``state`` loaded (``None``: a fresh start)."""
        engine = cls(rules)
        if state is not None:
            engine.load(state)
        return engine


def _finite_or_none(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def alert_minutes(frame: pd.DataFrame, *, tops: Mapping[int, Sequence[Mapping[str, Any]]] | None = None) -> list[AlertMinute]:
    """:class:`AlertMinute` of each row of a frame with ``minute``, ``ln_deci``, ``n_ships``, ``level``, ``percentile``.

    ``frame`` is, for example, stored minutes joined with
    :func:`service.risk.context.context_frame` on ``minute``; ``tops`` maps a
    minute (epoch ms) to its top contributors when known.
    """
    ms = pd.DatetimeIndex(frame["minute"]).tz_convert("UTC").as_unit("ms").asi8.tolist()
    out = []
    for m, x, n, lv, p in zip(
        ms, frame["ln_deci"].tolist(), frame["n_ships"].tolist(), frame["level"].tolist(),
        frame["percentile"].tolist(), strict=True,
    ):
        out.append(AlertMinute(int(m), float(x), int(n), str(lv), _finite_or_none(p), tuple((tops or {}).get(int(m), ()))))
    return out
