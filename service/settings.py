"""One typed settings object for every program of the project.

``load_settings(path)`` reads a TOML file (``config/default.toml`` when no
path is given), applies environment overrides named
``DECI_<SECTION>__<KEY>`` (for example ``DECI_STORE__DATABASE_URL``), and
validates the result. Unknown keys, wrong types and inconsistent values stop
start-up with a :class:`~ingest.errors.ConfigError` whose message names the
key and says how to fix it.

Paths in the file (``store.data_dir``, an area's ``geojson``, a
``sqlite:///`` database path) are kept as written; :meth:`Settings.resolve`
makes relative data paths absolute against the working directory and area
files against the config file's directory.
"""

from __future__ import annotations

import difflib
import json
import os
import re
import tomllib
from pathlib import Path
from typing import Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ingest.errors import ConfigError
from ingest.units import EARTH_RADIUS_M

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = PROJECT_ROOT / "config" / "default.toml"
ENV_PREFIX = "DECI_"

CoordMode = Literal["degrees", "local"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EngineSettings(_Section):
    coeff: float = Field(1000.0, ge=0)
    coord_mode: CoordMode = "degrees"
    earth_radius_m: float = Field(EARTH_RADIUS_M, gt=0)
    position_noise_m: float = Field(0.0, ge=0, allow_inf_nan=False)
    """AIS position uncertainty σ (metres) added as σ² I to every neighbourhood's covariance (method §11); 0 = thesis."""
    kernel: Literal["auto", "numba", "numpy"] = "auto"
    """Moments kernel of service.engine: compiled (numba), the numpy reference, or auto (numba when installed)."""


class SnapshotSettings(_Section):
    minute_s: int = Field(60, ge=60, le=60)
    hold_s: float = Field(0.0, ge=0)
    interval_window_s: float = Field(600.0, gt=0)
    max_gap_s: float = Field(600.0, gt=0)
    dedup_window_s: float = Field(10.0, ge=0)
    min_distance_m: float = Field(1.0, gt=0)
    default_length_m: float = Field(0.0, ge=0)


class ColumnMapping(_Section):
    """Generic export: our field name = the file's column name."""

    time: str | None = None
    mmsi: str | None = None
    lat: str | None = None
    lon: str | None = None
    sog_knots: str | None = None
    cog_deg: str | None = None
    heading_deg: str | None = None
    length_m: str | None = None
    ship_class: str | None = None


class IngestSettings(_Section):
    fragment_expiry_s: float = Field(10.0, gt=0)
    lateness_s: float = Field(5.0, ge=0)
    rejects_file: str = ""
    reconnect_min_s: float = Field(0.5, gt=0)
    reconnect_max_s: float = Field(30.0, gt=0)
    silence_timeout_s: float = Field(60.0, gt=0)
    max_line_bytes: int = Field(65536, ge=128)
    trailing_epoch: bool = False
    decoder: str = "fast"
    columns: ColumnMapping = ColumnMapping()

    @field_validator("decoder")
    @classmethod
    def _known_decoder(cls, value: str) -> str:
        from ingest.nmea import DECODERS

        if value not in DECODERS:
            close = difflib.get_close_matches(value, DECODERS, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ValueError(f"unknown decoder {value!r}: {hint}use one of {', '.join(DECODERS)}")
        return value


class StoreSettings(_Section):
    data_dir: str = "var"
    database_url: str = "sqlite:///var/deci.sqlite"
    write_ships: bool = True
    sql_ships_days: float = Field(31.0, ge=0)
    busy_timeout_s: float = Field(60.0, ge=0)
    retry_min_s: float = Field(1.0, gt=0)
    retry_max_s: float = Field(60.0, gt=0)
    down_after_s: float = Field(30.0, ge=0)
    max_pending_minutes: int = Field(1440, ge=1)
    check_data_dir: bool = True
    min_free_mb: float = Field(16.0, ge=0)


class ApiSettings(_Section):
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    api_keys: tuple[str, ...] = ()
    cors_origins: tuple[str, ...] = ()
    default_page_size: int = Field(1440, gt=0)
    max_page_size: int = Field(10000, gt=0)
    max_request_bytes: int = Field(65536, gt=0)
    live_fresh_s: float = Field(180.0, gt=0)
    stream_poll_s: float = Field(1.0, gt=0)
    max_range_days: float = Field(3660.0, gt=0)
    reports_dir: str = "reports"

    @field_validator("api_keys")
    @classmethod
    def _hex_digests(cls, keys: tuple[str, ...]) -> tuple[str, ...]:
        for key in keys:
            if len(key) != 64 or any(c not in "0123456789abcdef" for c in key.lower()):
                raise ValueError(
                    "api_keys holds SHA-256 hex digests, not tokens: store "
                    "`python -c \"import hashlib,sys; print(hashlib.sha256(sys.argv[1].encode()).hexdigest())\" TOKEN`"
                )
        return tuple(k.lower() for k in keys)

    @model_validator(mode="after")
    def _pages(self) -> ApiSettings:
        if self.default_page_size > self.max_page_size:
            raise ValueError("default_page_size must not exceed max_page_size")
        return self


class DashboardSettings(_Section):
    tile_url: str = ""


class SimulateSettings(_Section):
    ships: int = Field(30, ge=1)
    seed: int = 1
    speed: float = Field(1.0, ge=0)


class ContextSettings(_Section):
    """``[context]``: how a minute is placed against its baseline (service.risk.context)."""

    baseline_days: int = Field(28, ge=1, le=3660)
    min_baseline_minutes: int = Field(60, ge=0)
    levels_elevated: float = Field(90.0, ge=0, le=100)
    levels_high: float = Field(99.0, ge=0, le=100)

    @model_validator(mode="after")
    def _ordered(self) -> ContextSettings:
        if self.levels_elevated > self.levels_high:
            raise ValueError("levels_elevated must not exceed levels_high (percentiles, 0-100)")
        return self


class AreaContextSettings(_Section):
    """An area's ``context = {...}``: overrides of ``[context]`` and optional fixed ln DECI limits."""

    baseline_days: int | None = Field(None, ge=1, le=3660)
    min_baseline_minutes: int | None = Field(None, ge=0)
    levels_elevated: float | None = Field(None, ge=0, le=100)
    levels_high: float | None = Field(None, ge=0, le=100)
    elevated_ln_deci: float | None = None
    high_ln_deci: float | None = None

    @model_validator(mode="after")
    def _ordered(self) -> AreaContextSettings:
        if self.elevated_ln_deci is not None and self.high_ln_deci is not None and self.elevated_ln_deci > self.high_ln_deci:
            raise ValueError("elevated_ln_deci must not exceed high_ln_deci")
        return self


class AreaSettings(_Section):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$")
    bbox: tuple[float, float, float, float] | None = None
    geojson: str | None = None
    timezone: str = "UTC"
    coord_mode: CoordMode | None = None
    position_noise_m: float | None = Field(None, ge=0, allow_inf_nan=False)
    context: AreaContextSettings = AreaContextSettings()

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, tz: str) -> str:
        try:
            ZoneInfo(tz)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown time zone {tz!r}: use an IANA name such as 'Europe/Rome' or 'UTC'") from None
        return tz

    @model_validator(mode="after")
    def _one_shape(self) -> AreaSettings:
        if (self.bbox is None) == (self.geojson is None):
            raise ValueError("give exactly one of bbox = [lon_min, lat_min, lon_max, lat_max] or geojson = 'file'")
        if self.bbox is not None:
            lon0, lat0, lon1, lat1 = self.bbox
            if not (-180 <= lon0 < lon1 <= 180 and -90 <= lat0 < lat1 <= 90):
                raise ValueError("bbox must be [lon_min, lat_min, lon_max, lat_max] with min < max, in degrees")
        return self


class AlertRuleSettings(_Section):
    """One ``[[alerts.rules]]`` entry (service.risk.alerts.AlertRule)."""

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]*$")
    area: str = "*"
    level: Literal["elevated", "high"] | None = None
    above_ln_deci: float | None = None
    for_minutes: int = Field(3, ge=1)
    clear_minutes: int = Field(10, ge=1)
    cooldown_minutes: int = Field(30, ge=0)

    @model_validator(mode="after")
    def _one_threshold(self) -> AlertRuleSettings:
        if (self.level is None) == (self.above_ln_deci is None):
            raise ValueError(
                f"rule {self.name!r}: give exactly one of level = \"elevated\" | \"high\" or above_ln_deci = NUMBER"
            )
        return self


class WebhookSettings(_Section):
    """One ``[[alerts.webhooks]]`` receiver (Standard Webhooks 1.0)."""

    url: str
    secret: str
    rules: tuple[str, ...] = ()

    @field_validator("url")
    @classmethod
    def _http(cls, url: str) -> str:
        if not re.match(r"^https?://[^/\s]+", url):
            raise ValueError(f"webhook url must be an http:// or https:// URL, not {url!r}")
        return url

    @field_validator("secret")
    @classmethod
    def _whsec(cls, secret: str) -> str:
        from service.risk.webhooks import secret_key

        try:
            secret_key(secret)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return secret


class AlertsSettings(_Section):
    """``[alerts]``: rules, webhook receivers and their delivery."""

    rules: tuple[AlertRuleSettings, ...] = ()
    webhooks: tuple[WebhookSettings, ...] = ()
    max_attempts: int = Field(8, ge=1)
    timeout_s: float = Field(5.0, gt=0)
    retry_min_s: float = Field(5.0, gt=0)
    retry_max_s: float = Field(600.0, gt=0)

    @model_validator(mode="after")
    def _names(self) -> AlertsSettings:
        names = [r.name for r in self.rules]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"alert rule names must be unique; repeated: {', '.join(dupes)}")
        for hook in self.webhooks:
            for rule in hook.rules:
                if rule not in names:
                    close = difflib.get_close_matches(rule, names, n=1)
                    hint = f"did you mean {close[0]!r}? " if close else ""
                    raise ValueError(
                        f"webhook {hook.url}: unknown rule {rule!r} ({hint}rules: {', '.join(names) or '(none)'})"
                    )
        if self.retry_min_s > self.retry_max_s:
            raise ValueError("retry_min_s must not exceed retry_max_s")
        return self


class Settings(_Section):
    """Every setting of the service; see ``config/default.toml`` for each key's meaning."""

    engine: EngineSettings = EngineSettings()
    snapshot: SnapshotSettings = SnapshotSettings()
    ingest: IngestSettings = IngestSettings()
    store: StoreSettings = StoreSettings()
    api: ApiSettings = ApiSettings()
    dashboard: DashboardSettings = DashboardSettings()
    simulate: SimulateSettings = SimulateSettings()
    context: ContextSettings = ContextSettings()
    alerts: AlertsSettings = AlertsSettings()
    areas: tuple[AreaSettings, ...] = ()
    config_path: str | None = None
    """Where the settings were read from (set by :func:`load_settings`)."""

    @model_validator(mode="after")
    def _unique_areas(self) -> Settings:
        names = [a.name for a in self.areas]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"area names must be unique; repeated: {', '.join(dupes)}")
        for rule in self.alerts.rules:
            if rule.area != "*" and rule.area not in names:
                close = difflib.get_close_matches(rule.area, names, n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise ValueError(
                    f"alert rule {rule.name!r}: unknown area {rule.area!r} ({hint}use \"*\" or one of: {', '.join(names) or '(none)'})"
                )
        return self

    # ------------------------------------------------------------------ helpers

    def area(self, name: str) -> AreaSettings:
        """The area called ``name``; :class:`ConfigError` listing the known ones otherwise."""
        for a in self.areas:
            if a.name == name:
                return a
        known = ", ".join(a.name for a in self.areas) or "(none configured)"
        raise ConfigError(f"unknown area {name!r}; configured areas: {known}", details={"area": name})

    def coord_mode_of(self, area: AreaSettings) -> str:
        """The coordinate mode used for ``area`` (its own, else ``engine.coord_mode``)."""
        return area.coord_mode or self.engine.coord_mode

    def position_noise_m_of(self, area: AreaSettings) -> float:
        """The position noise σ in metres used for ``area`` (its own, else ``engine.position_noise_m``)."""
        return self.engine.position_noise_m if area.position_noise_m is None else area.position_noise_m

    @property
    def config_dir(self) -> Path:
        return Path(self.config_path).resolve().parent if self.config_path else DEFAULT_CONFIG.parent

    def geojson_path(self, area: AreaSettings) -> Path | None:
        """Absolute path of an area's GeoJSON file (relative to the config file)."""
        if area.geojson is None:
            return None
        p = Path(area.geojson)
        return p if p.is_absolute() else self.config_dir / p

    @property
    def data_dir(self) -> Path:
        return Path(self.store.data_dir).resolve()

    @property
    def parquet_dir(self) -> Path:
        return self.data_dir / "parquet"

    def with_overrides(self, **sections: dict[str, Any]) -> Settings:
        """A copy with some keys replaced, validated like a file: ``with_overrides(store={...})``."""
        data = self.model_dump()
        for section, values in sections.items():
            if section == "areas":
                data["areas"] = values
            else:
                data.setdefault(section, {}).update(values)
        return _validate(data, source="overrides")


def _parse_env_value(raw: str) -> Any:
    """Environment values: TOML literals when they parse (numbers, booleans, arrays), else strings."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


LIST_KEYS = {("api", "api_keys"), ("api", "cors_origins")}
"""Keys whose environment value may also be a plain comma-separated list."""


def _apply_env(data: dict[str, Any], environ: dict[str, str]) -> None:
    sections = [s for s in Settings.model_fields if s not in ("areas", "config_path")]
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX) or "__" not in name:
            continue
        section, *path = name[len(ENV_PREFIX) :].lower().split("__")
        if section == "areas":
            raise ConfigError(f"{name}: areas cannot be set from the environment; edit the config file")
        if section not in sections or not path or not all(path):
            raise ConfigError(
                f"{name}: not a setting; use DECI_<SECTION>__<KEY> with a section among {', '.join(sections)}"
            )
        model: Any = Settings.model_fields[section].annotation
        table = data.setdefault(section, {})
        for depth, key in enumerate(path):
            fields = getattr(model, "model_fields", {})
            if key not in fields:
                where = ".".join([section, *path[:depth]])
                close = difflib.get_close_matches(key, list(fields), n=1)
                hint = f"did you mean {ENV_PREFIX}{'__'.join([section, *path[:depth], close[0]]).upper()}? " if close else ""
                raise ConfigError(
                    f"{name}: unknown key {key!r} in [{where}] ({hint}known keys: {', '.join(fields)})"
                )
            if not isinstance(table, dict):
                raise ConfigError(f"{name}: [{section}] is not a table in the config file")
            if depth < len(path) - 1:
                model = _model_of(fields[key].annotation)
                table = table.setdefault(key, {})
                continue
            value = _parse_env_value(raw)
            if (section, key) in LIST_KEYS and isinstance(value, str):
                value = [part.strip() for part in value.split(",") if part.strip()]
            table[key] = value


def _model_of(ann: Any) -> Any:
    """The settings model inside an annotation (``tuple[M, ...]``, ``M | None`` or ``M``)."""
    if hasattr(ann, "model_fields"):
        return ann
    for arg in getattr(ann, "__args__", ()):
        if hasattr(arg, "model_fields"):
            return arg
    return ann


def _hint_for(loc: tuple[Any, ...], kind: str) -> str:
    path = [str(p) for p in loc if not isinstance(p, int)]
    if kind == "extra_forbidden" and path:
        model: Any = Settings
        for part in path[:-1]:
            field = model.model_fields.get(part) if hasattr(model, "model_fields") else None
            if field is None:
                break
            model = _model_of(field.annotation)
        known = list(getattr(model, "model_fields", {}))
        close = difflib.get_close_matches(path[-1], known, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        return f"{hint}known keys here: {', '.join(k for k in known if k != 'config_path')}; remove or rename it"
    if kind in ("float_parsing", "int_parsing", "bool_parsing", "int_from_float"):
        return "write numbers and booleans without quotes (port = 8000, write_ships = true)"
    return ""


def _validate(data: dict[str, Any], *, source: str) -> Settings:
    try:
        return Settings.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            hint = _hint_for(tuple(err["loc"]), err["type"])
            msg = err["msg"].removeprefix("Value error, ")
            lines.append(f"  {loc}: {msg}" + (f" ({hint})" if hint else ""))
        raise ConfigError(
            f"invalid configuration in {source}:\n" + "\n".join(lines),
            details={"errors": [{"loc": list(map(str, e["loc"])), "msg": e["msg"]} for e in exc.errors()]},
        ) from None


def load_settings(path: str | os.PathLike[str] | None = None, *, environ: dict[str, str] | None = None) -> Settings:
    """Read, override from the environment and validate the configuration.

    Parameters
    ----------
    path : path-like, optional
        A TOML file; ``config/default.toml`` when omitted (or when the
        environment variable ``DECI_CONFIG`` names another file).
    environ : dict, optional
        Environment to read overrides from (``os.environ`` by default).

    Raises
    ------
    ConfigError
        When the file is missing or not TOML, or a key is unknown or invalid;
        the message names the key and the fix.
    """
    env = dict(os.environ if environ is None else environ)
    chosen = Path(path) if path is not None else Path(env.get("DECI_CONFIG", DEFAULT_CONFIG))
    try:
        text = chosen.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"config file {chosen} not found: pass --config PATH, or copy config/default.toml and edit it"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{chosen} is not valid TOML: {exc}") from None
    if "config_path" in data:
        raise ConfigError(f"{chosen}: 'config_path' is set by the loader, remove it from the file")
    _apply_env(data, env)
    data["config_path"] = str(chosen.resolve())
    settings = _validate(data, source=str(chosen))
    for area in settings.areas:
        gj = settings.geojson_path(area)
        if gj is not None and not gj.is_file():
            raise ConfigError(
                f"area {area.name!r}: geojson file {gj} not found (paths are relative to the config file)"
            )
    return settings


def redact_url(url: str) -> str:
    """A database URL fit for logs and messages: its password replaced by ``***``.

    >>> redact_url("postgresql+psycopg://deci:s3cret@db.example:5432/deci")
    'postgresql+psycopg://deci:***@db.example:5432/deci'
    >>> redact_url("sqlite:///var/deci.sqlite")
    'sqlite:///var/deci.sqlite'
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(url).render_as_string(hide_password=True)
    except (ArgumentError, ValueError, TypeError):  # not a URL SQLAlchemy reads: hide any user:password@
        return _USERINFO.sub(r"\1***@", str(url))


_USERINFO = re.compile(r"(//[^/:@]*:)[^@/]*@")


def settings_as_json(settings: Settings) -> str:
    """The effective settings as JSON (API keys and database password redacted), for logs and ``--print-config``."""
    data = settings.model_dump()
    data["api"]["api_keys"] = [f"{k[:8]}…" for k in data["api"]["api_keys"]]
    data["store"]["database_url"] = redact_url(data["store"]["database_url"])
    for hook in data["alerts"]["webhooks"]:
        hook["secret"] = "whsec_***"
    return json.dumps(data, indent=2, default=str)
