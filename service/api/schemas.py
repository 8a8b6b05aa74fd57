"""Response models of the API (they are also its OpenAPI documentation).

Times are ISO 8601 strings in UTC with an explicit ``+00:00`` offset; a
minute is named by its start. ``ln_deci`` is ``ln(DECI)`` (natural log), or
``0`` when ``DECI`` is ``0`` (docs/method.md §2).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from starlette.responses import Response

Time = str


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorOut(_Model):
    """The one error shape of every 4xx/5xx answer."""

    status: int = Field(description="HTTP status, repeated in the body")
    code: str = Field(description="machine-readable reason, e.g. not_found, invalid_parameter, unauthorized")
    message: str = Field(description="what went wrong and how to fix it; names the parameter at fault")
    details: dict[str, Any] = Field(description="extra facts, e.g. {'parameter': 'start'}")


class AreaOut(_Model):
    name: str = Field(description="area name, as in the config")
    timezone: str = Field(description="IANA time zone used for monthly / hourly / daily binning")
    coord_mode: Literal["degrees", "local"] = Field(description="coordinate mode of the area's engine input")
    position_noise_m: float = Field(
        description="position noise σ (metres) added to every neighbourhood's covariance; 0 = the thesis's "
        "index (engine.position_noise_m, or the area's own)")
    geometry: dict[str, Any] = Field(description="GeoJSON geometry of the area (Polygon or MultiPolygon), lon/lat")
    first_minute: Time | None = Field(description="first stored minute (null when none)")
    last_minute: Time | None = Field(description="last stored minute (null when none)")


class ContextOut(_Model):
    """Where a minute stands against its own history (service.risk.context)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"percentile": 97.25, "level": "elevated", "baseline_minutes": 1680,
                                         "trend_15m": 0.42}]},
    )

    percentile: float | None = Field(
        description="mid-rank of the minute's ln_deci among the baseline: the area's stored minutes of the same "
        "local hour in the context.baseline_days days before it, 100 (count below + count equal / 2) / N; "
        "null when the baseline is empty"
    )
    level: Literal["unknown", "normal", "elevated", "high"] = Field(
        description="high: percentile >= context.levels_high (or ln_deci >= the area's high_ln_deci); elevated "
        "likewise; unknown while the baseline holds fewer than context.min_baseline_minutes minutes"
    )
    baseline_minutes: int = Field(description="N, the minutes in the baseline")
    trend_15m: float | None = Field(
        description="ln_deci minus the mean ln_deci of the stored minutes of the 15 minutes before; null when none"
    )


class TopShipOut(_Model):
    """One of the ships carrying most of a minute's DECI."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"mmsi": 247123456, "share": 0.93, "deci": 1520.4, "k": 3,
                                         "neighbours": [247000111, 247000222], "nearest_m": 85.2,
                                         "sog_knots": 0.5, "length_m": 120.0}]},
    )

    mmsi: int
    share: float = Field(description="deci_i / the sum of every ship's deci (0..1)")
    deci: float = Field(description="the ship's 1/h")
    k: int = Field(description="neighbourhood size (len(neighbours) + 1)")
    neighbours: list[int] = Field(description="MMSIs inside the ship's search radius, in engine coordinates")
    nearest_m: float | None = Field(description="great-circle metres to the nearest other ship; null when alone")
    sog_knots: float | None = Field(description="speed over ground, knots (null: not available)")
    length_m: float | None = Field(description="length, metres (null: unknown)")


EXPLANATION = Field(
    description="one plain sentence on where the minute's DECI comes from, e.g. \"93 % of this minute's DECI "
    "comes from 2 ships 85 m apart near 38.19 N 15.56 E\"; null when the store keeps no per-ship rows",
    examples=["93 % of this minute's DECI comes from 2 ships 85 m apart near 38.19 N 15.56 E"],
)
TOP = Field(description="up to 5 ships of largest share, largest first (empty when no ship contributes or the store "
            "keeps no per-ship rows)")


NO_LENGTH_DOC = ("ships whose length is unknown (no static report with dimensions, no length column, no "
                 "snapshot.default_length_m): their search radius is 0; 0 in minutes stored before it was counted")
NO_INTERVAL_DOC = "ships with no report interval (fewer than two reports in the interval window): radius 0"


class MinuteOut(_Model):
    minute: Time = Field(description="start of the minute, UTC")
    deci: float = Field(description="DECI of the minute (mean of the ships' 1/h; 0 when every h is 0)")
    ln_deci: float = Field(description="ln(DECI), 0 when DECI is 0")
    n_ships: int = Field(description="ships in the snapshot")
    n_moving: int = Field(description="ships with a search radius > 0")
    n_no_length: int = Field(description=NO_LENGTH_DOC)
    n_no_interval: int = Field(description=NO_INTERVAL_DOC)
    context: ContextOut | None = Field(None, description="with ?context=true only")


class ShipOut(_Model):
    mmsi: int
    lon: float = Field(description="longitude, degrees")
    lat: float = Field(description="latitude, degrees")
    x_deg: float = Field(description="engine x coordinate, degrees (coord_mode)")
    y_deg: float = Field(description="engine y coordinate, degrees (coord_mode)")
    sog_knots: float | None = Field(description="speed over ground, knots (null: not available)")
    ship_class: str | None = Field(description="AIS class A or B")
    length_m: float | None = Field(description="length (to_bow + to_stern), metres; null: unknown")
    interval_s: float | None = Field(description="mean report interval t, seconds (docs/method.md §5)")
    d_min_deg: float | None = Field(description="distance to the nearest other ship, degrees (floored)")
    radius_deg: float | None = Field(description="search radius r, degrees (0: not moving or unknown; null: infinite)")
    k: int = Field(description="neighbourhood size")
    entropy: float = Field(description="differential entropy h of the neighbourhood, nats")
    deci: float = Field(description="the ship's 1/h (0 when h is 0)")


class LiveOut(_Model):
    area: str
    minute: Time = Field(description="the latest closed (stored) minute, UTC")
    deci: float
    ln_deci: float
    n_ships: int
    n_moving: int
    n_no_length: int = Field(description=NO_LENGTH_DOC)
    n_no_interval: int = Field(description=NO_INTERVAL_DOC)
    coord_mode: str
    age_s: float = Field(description="seconds since the minute closed (now - (minute + 60 s))")
    context: ContextOut
    top: list[TopShipOut] = TOP
    explanation: str | None = EXPLANATION
    ships: list[ShipOut] | None = Field(None, description="per-ship rows, with ?ships=true only")


class MinutesPage(_Model):
    area: str
    items: list[MinuteOut] = Field(description="minutes in time order")
    next_cursor: str | None = Field(description="pass as ?cursor= for the next page; null on the last page")


class ShipFeature(_Model):
    type: Literal["Feature"] = "Feature"
    geometry: dict[str, Any] = Field(description="GeoJSON Point [lon, lat]")
    properties: dict[str, Any] = Field(
        description="mmsi, sog_knots, ship_class, length_m, interval_s, d_min_deg, radius_deg, k, entropy (h), "
        "deci, x_deg, y_deg; share (deci / the minute's sum of deci), neighbours (MMSIs inside the search radius, "
        "k = len(neighbours) + 1), nearest_m (great-circle metres to the nearest other ship, null when alone)"
    )


class ShipCollection(_Model):
    type: Literal["FeatureCollection"] = "FeatureCollection"
    features: list[ShipFeature]


class SnapshotOut(_Model):
    area: str
    minute: Time
    deci: float
    ln_deci: float
    n_ships: int
    n_moving: int
    n_no_length: int = Field(description=NO_LENGTH_DOC)
    n_no_interval: int = Field(description=NO_INTERVAL_DOC)
    coord_mode: str
    ships: ShipCollection = Field(description="the ships of the minute as GeoJSON points (thesis Figure 21)")
    top: list[TopShipOut] = TOP
    explanation: str | None = EXPLANATION


class AlertOut(_Model):
    """An alert: an episode of an area's minutes at or above a rule's level or threshold."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={"examples": [{
            "id": "al_3f2a9c0d1e", "area": "messina", "rule": "high-any", "state": "closed",
            "opened_minute": "2026-03-01T12:00:00+00:00", "closed_minute": "2026-03-01T12:25:00+00:00",
            "peak_minute": "2026-03-01T12:07:00+00:00", "peak_ln_deci": 10.18, "peak_percentile": 99.9,
            "top": [{"mmsi": 247123456, "share": 0.93, "deci": 1520.4, "k": 3, "neighbours": [247000111],
                     "nearest_m": 85.2, "sog_knots": 0.5, "length_m": 120.0}],
            "updated_at": "2026-03-01T12:25:04+00:00"}]},
    )

    id: str = Field(description="stable id of the episode (the same in every run over the same minutes)")
    area: str
    rule: str = Field(description="the [[alerts.rules]] name")
    state: Literal["open", "closed"]
    opened_minute: Time = Field(description="first minute of the run that opened it")
    closed_minute: Time | None = Field(description="the minute it closed (null while open)")
    peak_minute: Time = Field(description="the minute of its highest ln_deci")
    peak_ln_deci: float
    peak_percentile: float | None = Field(description="percentile of the peak minute (null: baseline too short)")
    top: list[dict[str, Any]] = Field(description="the peak minute's top contributors (as /live's top)")
    updated_at: Time = Field(description="last change of the row")


class AlertsPage(_Model):
    items: list[AlertOut] = Field(description="alerts, newest first (by opened_minute)")
    next_cursor: str | None = Field(description="pass as ?cursor= for the next page; null on the last page")


class OverviewItem(_Model):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{
            "area": "messina", "minute": "2026-03-01T12:07:00+00:00", "ln_deci": 10.18, "n_ships": 41,
            "n_moving": 30, "age_s": 4.2, "context": {"percentile": 99.9, "level": "high",
                                                        "baseline_minutes": 1680, "trend_15m": 3.1},
            "open_alerts": 1}]},
    )

    area: str
    minute: Time | None = Field(description="the newest stored minute (null: no data yet)")
    ln_deci: float | None
    n_ships: int | None
    n_moving: int | None
    age_s: float | None = Field(description="seconds since that minute closed")
    context: ContextOut | None = Field(description="the newest minute's context (null: no data yet)")
    open_alerts: int = Field(description="alerts of the area in state open")


class OverviewOut(_Model):
    items: list[OverviewItem] = Field(
        description="every configured area, by level (high, elevated, normal, unknown, no data) then percentile, "
        "highest first"
    )


class MonthOut(_Model):
    month: str = Field(description="YYYY-MM in the area's time zone")
    max: float = Field(description="log: max ln_deci; linear: ln(max DECI)")
    min: float = Field(description="log: min ln_deci; linear: ln(min DECI)")
    mean: float = Field(description="log: mean ln_deci; linear: ln(mean DECI)")
    minutes: int = Field(description="stored minutes in the month (minutes with no ship have no row)")
    mean_deci: float = Field(description="mean DECI (linear), on both scales")


class MonthlyOut(_Model):
    area: str
    timezone: str
    scale: Literal["log", "linear"] = Field(
        description="log: statistics of ln_deci (thesis Table 10); linear: ln of the statistics of DECI"
    )
    items: list[MonthOut]


class HourOut(_Model):
    month: str = Field(description="YYYY-MM in the area's time zone")
    hour: int = Field(ge=0, le=23, description="hour of day 0-23 in the area's time zone")
    mean: float = Field(description="log: mean ln_deci; linear: ln(mean DECI)")
    minutes: int = Field(description="stored minutes in the cell")
    mean_deci: float = Field(description="mean DECI (linear), on both scales")


class HourlyOut(_Model):
    area: str
    timezone: str
    scale: Literal["log", "linear"]
    items: list[HourOut] = Field(description="by month, then hour; cells with no minute are absent")


class DayHourOut(_Model):
    date: str = Field(description="YYYY-MM-DD in the area's time zone")
    hour: int = Field(ge=0, le=23, description="hour of day in the area's time zone")
    minute: Time = Field(description="the first stored minute of that hour, UTC")
    ln_deci: float = Field(description="point=first: the first minute's ln_deci; point=mean: the hour's mean of "
                           "ln_deci")
    deci: float = Field(description="point=first: the first minute's DECI; point=mean: the hour's mean DECI")
    n_ships: int | float = Field(description="point=first: the first minute's count; point=mean: the hour's mean")
    n_moving: int | float = Field(description="as n_ships")
    minutes: int = Field(description="stored minutes in the hour")


class DailyOut(_Model):
    area: str
    timezone: str
    date: str | None = Field(description="the one date asked for (date=, or start = end), else null")
    start: str = Field(description="first date, YYYY-MM-DD in the area's time zone")
    end: str = Field(description="last date, inclusive")
    point: Literal["first", "mean"] = Field(description="first: each hour's first stored minute; mean: the "
                                            "means over each hour's stored minutes")
    items: list[DayHourOut] = Field(description="by date, then hour; hours with no stored minute are absent")


class DashboardConfigOut(_Model):
    tile_url: str = Field(description="base-map tile URL template ({z}/{x}/{y}); empty = no tiles")


class FeedConfigOut(_Model):
    default_page_size: int = Field(description="/minutes page size when no limit is given")
    max_page_size: int = Field(description="largest accepted ?limit")
    stream_poll_s: float = Field(description="how often the live feed looks for new minutes, seconds")
    live_fresh_s: float = Field(description="/readyz calls the feed stale past this age, seconds")
    max_range_days: float = Field(description="longest time range of one /minutes, /monthly or /hourly request, days")


class ReportFolderOut(_Model):
    period: str = Field(description="YYYY-MM (a month's report) or YYYY (a year's)")
    files: list[str] = Field(description="the files of the folder, e.g. report.html, report.json, daily_trend.svg")
    html: str | None = Field(description="URL of report.html (null when the folder has none)")


class ReportsOut(_Model):
    area: str
    items: list[ReportFolderOut] = Field(description="report folders, oldest period first")


class AreaContextConfigOut(_Model):
    baseline_days: int = Field(description="days of same-hour minutes the percentile compares with")
    min_baseline_minutes: int = Field(description="fewer baseline minutes than this: level unknown")
    levels_elevated: float = Field(description="percentile at or above which a minute is elevated")
    levels_high: float = Field(description="percentile at or above which a minute is high")
    elevated_ln_deci: float | None = Field(description="fixed ln DECI limit for elevated (overrides the percentile)")
    high_ln_deci: float | None = Field(description="fixed ln DECI limit for high (overrides the percentile)")


class ConfigOut(_Model):
    dashboard: DashboardConfigOut
    api: FeedConfigOut
    context: dict[str, AreaContextConfigOut] = Field(
        default_factory=dict, description="each area's context settings ([context] with its per-area overrides)")


class HealthOut(_Model):
    status: Literal["ok"] = "ok"


class ReadyAreaOut(_Model):
    last_minute: Time | None
    age_s: float | None
    fresh: bool
    n_ships: int | None = Field(None, description="ships of the last minute")
    n_no_length: int | None = Field(None, description="of them, ships of unknown length (radius 0)")
    n_no_interval: int | None = Field(None, description="of them, ships with no report interval (radius 0)")
    data_quality: str | None = Field(
        None, description="a warning when more than 20 % of the last minute's ships have no length (their "
        "radius is 0, DECI undercounts) and what to do; null otherwise. Never fails readiness.")


class ComponentOut(_Model):
    state: Literal["ok", "degraded", "down"] = Field(description="down fails /readyz; degraded is reported only")
    message: str
    since: Time = Field(description="when the component entered this state")
    process: str = Field(description="the process that reported it")


class WebhooksOut(_Model):
    pending: int = Field(description="webhook deliveries waiting in the outbox (new or being retried)")
    failed: int = Field(description="deliveries given up after alerts.max_attempts")
    delivered: int = Field(description="deliveries a receiver accepted")
    last_error: dict[str, Any] | None = Field(
        description="the newest delivery error: url (without query), state, attempts, error, created_at"
    )


class ReadyOut(_Model):
    status: Literal["ready"] = "ready"
    store: Literal["ok"] = "ok"
    areas: dict[str, ReadyAreaOut]
    webhooks: WebhooksOut | None = Field(None, description="the webhook outbox (null: the store has no outbox)")
    components: dict[str, ComponentOut] = Field(
        default_factory=dict,
        description="feed sources, the store writer, ... as reported by the worker(s) and this process",
    )


class JSONBytes(Response):
    """A JSON body encoded in advance (cached aggregates, pages built without models)."""

    media_type = "application/json"


def encode(model: BaseModel) -> bytes:
    """A response model as the JSON the route would send."""
    return model.model_dump_json().encode()
