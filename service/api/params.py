"""Parsing and formatting of the API's time parameters.

Times in: ISO 8601, with an offset (``2026-03-01T12:00:00+01:00``, ``...Z``)
or without (then UTC); a bare date means its midnight UTC. Times out: ISO 8601
in UTC with an explicit ``+00:00``. Months are ``YYYY-MM``, dates
``YYYY-MM-DD``, both in the area's time zone. Every failure is an
:class:`~ingest.errors.InputError` (422) naming the parameter, including
times, months and dates outside years 1-9999 (before or after their offset or
time zone is applied) and spans whose end would leave the calendar.

A ``+`` in a URL's query means a space: an offset written ``+01:00`` without
encoding it as ``%2B`` arrives as `` 01:00``; :func:`parse_time` recognises
that case and says how to write it. Examples in messages are URL-safe.
"""

from __future__ import annotations

import base64
import binascii
import calendar
import re
from datetime import UTC, date, datetime
from zoneinfo import ZoneInfo

from service.api.errors import invalid_parameter

_MONTH = re.compile(r"^(\d{4})-(\d{2})$")
_SPACED_OFFSET = re.compile(r"^(\d{4}-\d{2}-\d{2}[T ]\d{2}(:?\d{2}){0,2}(\.\d+)?) +(\d{2}(:?\d{2})?)$")
"""A time whose ``+HH:MM`` offset lost its ``+`` to URL decoding (``+`` in a query is a space)."""

TIME_EXAMPLES = "2026-03-01T12:00:00Z or 2026-03-01T13:00:00%2B01:00 (a + in a URL is written %2B)"
"""URL-safe examples of a time, for the messages."""


def parse_time(name: str, raw: str | None) -> datetime | None:
    """An ISO 8601 time as an aware UTC datetime (``None`` stays ``None``)."""
    if raw is None or raw == "":
        return None
    text = raw.strip()
    spaced = _SPACED_OFFSET.match(text)
    if spaced:
        fixed = f"{spaced.group(1)}+{spaced.group(4)}"
        raise invalid_parameter(
            name, f"{raw!r} looks like {fixed!r} whose + arrived as a space (a + in a URL means a space): "
            f"write + as %2B, or use Z, e.g. {spaced.group(1)}%2B{spaced.group(4)}",
        )
    try:
        value = datetime.fromisoformat(text)
    except ValueError:
        raise invalid_parameter(name, f"{raw!r} is not an ISO 8601 time; write e.g. {TIME_EXAMPLES}") from None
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
        raise invalid_parameter(name, f"a minute is required, e.g. {TIME_EXAMPLES}")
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
        if int(m.group(1)) < 1:
            raise invalid_parameter(name, f"{raw!r} is out of range: give a month of years 0001-9999")
        return raw.strip()
    value = parse_time(name, raw)
    assert value is not None
    try:
        local = value.astimezone(ZoneInfo(timezone))
    except OverflowError:
        raise invalid_parameter(name, f"{raw!r} is out of range: give a month of years 0001-9999") from None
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
    """Days from the first day of month ``first`` to the end of month ``last`` (both ``YYYY-MM``).

    Counted on day ordinals, so a span ending in December 9999 (whose next
    month is outside :class:`datetime.date`) has its length too.
    """
    y0, m0 = map(int, first.split("-"))
    y1, m1 = map(int, last.split("-"))
    last_day = date(y1, m1, calendar.monthrange(y1, m1)[1])
    return last_day.toordinal() + 1 - date(y0, m0, 1).toordinal()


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


def check_date_range(start_name: str, first: str, end_name: str, last: str, max_days: float) -> None:
    """Dates ``first..last`` (inclusive, ``YYYY-MM-DD``) must cover at most ``max_days`` days."""
    days = date.fromisoformat(last).toordinal() + 1 - date.fromisoformat(first).toordinal()
    if days > max_days:
        raise invalid_parameter(
            end_name,
            f"dates {first}..{last} cover {days:,} days, more than api.max_range_days = {max_days:g}; "
            f"give {start_name} and {end_name} closer together",
            range_days=days,
            max_range_days=max_days,
        )


def local_date(value: datetime, timezone: str) -> str:
    """The date ``YYYY-MM-DD`` of a stored (UTC) time in ``timezone``."""
    return utc(value).astimezone(ZoneInfo(timezone)).date().isoformat()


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
