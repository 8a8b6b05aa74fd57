"""Parsing and formatting of the API's time parameters.

Times in: ISO 8601, with an offset (``2026-03-01T12:00:00+01:00``, ``...Z``)
or without (then UTC); a bare date means its midnight UTC. Times out: ISO 8601
in UTC with an explicit ``+00:00``. Months are ``YYYY-MM``, dates
``YYYY-MM-DD``, both in the area's time zone. Every failure is an
:class:`~ingest.errors.InputError` (422) naming the parameter.
"""

from __future__ import annotations

import base64
import binascii
import re
from datetime import UTC, date, datetime
from zoneinfo import ZoneInfo

from service.api.errors import invalid_parameter

_MONTH = re.compile(r"^(\d{4})-(\d{2})$")


def parse_time(name: str, raw: str | None) -> datetime | None:
    """An ISO 8601 time as an aware UTC datetime (``None`` stays ``None``)."""
    if raw is None or raw == "":
        return None
    text = raw.strip()
    try:
        value = datetime.fromisoformat(text)
    except ValueError:
        raise invalid_parameter(
            name, f"{raw!r} is not an ISO 8601 time; write e.g. 2026-03-01T12:00:00Z or 2026-03-01T13:00:00+01:00"
        ) from None
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    try:
        return value.astimezone(UTC)
    except OverflowError:
        raise invalid_parameter(name, f"{raw!r} is out of range: give a time between years 1 and 9999 in UTC") from None


def parse_minute(name: str, raw: str) -> datetime:
    """A minute's name: an ISO 8601 time on a whole minute (seconds 0)."""
    value = parse_time(name, raw)
    if value is None:
        raise invalid_parameter(name, "a minute is required, e.g. 2026-03-01T12:00:00Z")
    if value.second or value.microsecond:
        raise invalid_parameter(name, f"{raw!r} is not the start of a minute; give seconds 00")
    return value


def parse_month(name: str, raw: str | None, timezone: str = "UTC") -> str | None:
    """A month ``YYYY-MM`` (an ISO date or time is accepted: its month in ``timezone``, the area's)."""
    if raw is None or raw == "":
        return None
    m = _MONTH.match(raw.strip())
    if m:
        if not 1 <= int(m.group(2)) <= 12:
            raise invalid_parameter(name, f"{raw!r}: month must be 01-12")
        return raw.strip()
    value = parse_time(name, raw)
    assert value is not None
    try:
        local = value.astimezone(ZoneInfo(timezone))
    except OverflowError:
        raise invalid_parameter(name, f"{raw!r} is out of range") from None
    return f"{local.year:04d}-{local.month:02d}"


def parse_date(name: str, raw: str) -> str:
    """A calendar date ``YYYY-MM-DD``."""
    try:
        return date.fromisoformat(raw.strip()).isoformat()
    except ValueError:
        raise invalid_parameter(name, f"{raw!r} is not a date; write YYYY-MM-DD, e.g. 2026-03-01") from None


def check_order(start_name: str, start: object | None, end_name: str, end: object | None) -> None:
    """``end`` must not come before ``start``."""
    if start is not None and end is not None and end < start:  # type: ignore[operator]
        raise invalid_parameter(end_name, f"{end} is before {start_name} {start}; swap them")


def check_range(start_name: str, start: datetime | None, end_name: str, end: datetime | None,
                max_days: float, *, stored: bool = False) -> None:
    """``[start, end)`` must span at most ``max_days`` days (``api.max_range_days``); open bounds pass.

    ``stored``: an open bound was filled with the store's first or last minute (the message says so).
    """
    if start is None or end is None:
        return
    days = (end - start).total_seconds() / 86400.0
    if days > max_days:
        what = "the stored minutes of the range" if stored else f"{start_name}..{end_name}"
        raise invalid_parameter(
            end_name,
            f"{what} span {days:,.1f} days, more than api.max_range_days = {max_days:g}; "
            f"give {start_name} and {end_name} and ask for shorter ranges one after another",
            range_days=round(days, 3),
            max_range_days=max_days,
        )


def month_span_days(first: str, last: str) -> int:
    """Days from the first day of month ``first`` to the end of month ``last`` (both ``YYYY-MM``)."""
    y0, m0 = map(int, first.split("-"))
    y1, m1 = map(int, last.split("-"))
    y1, m1 = (y1 + 1, 1) if m1 == 12 else (y1, m1 + 1)
    return (date(y1, m1, 1) - date(y0, m0, 1)).days


def check_month_range(start_name: str, first: str | None, end_name: str, last: str | None,
                      max_days: float) -> None:
    """Months ``first..last`` (inclusive) must cover at most ``max_days`` days; open bounds pass."""
    if first is None or last is None:
        return
    days = month_span_days(first, last)
    if days > max_days:
        raise invalid_parameter(
            end_name,
            f"months {first}..{last} cover {days:,} days, more than api.max_range_days = {max_days:g}; "
            f"give {start_name} and {end_name} closer together (open bounds are the stored months)",
            range_days=days,
            max_range_days=max_days,
        )


def utc(value: datetime) -> datetime:
    """A stored time as aware UTC (SQLite hands back naive UTC datetimes)."""
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def iso(value: datetime | None) -> str | None:
    """ISO 8601 in UTC with an explicit offset: ``2026-03-01T12:00:00+00:00``."""
    return None if value is None else utc(value).isoformat()


def encode_cursor(minute: datetime) -> str:
    """An opaque page cursor naming the last minute of a page."""
    return base64.urlsafe_b64encode(f"m1:{utc(minute).isoformat()}".encode()).decode().rstrip("=")


def decode_cursor(raw: str | None) -> datetime | None:
    if not raw:
        return None
    try:
        text = base64.urlsafe_b64decode(raw + "=" * (-len(raw) % 4)).decode()
        if not text.startswith("m1:"):
            raise ValueError(text)
        return utc(datetime.fromisoformat(text[3:]))
    except (ValueError, OverflowError, binascii.Error, UnicodeDecodeError):
        raise invalid_parameter(
            "cursor", "not a cursor of this API; pass the next_cursor of the previous page unchanged"
        ) from None
