"""Options shared by subcommands: --config, -v/-q and the log set-up, times given on the command line."""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import os
import re
import sys
from datetime import UTC, datetime, timedelta
from typing import Any

from ingest.errors import ConfigError, InputError

PROJECT_LOGGERS = ("deci", "service", "ingest")
"""Logger names of this project; other libraries' loggers (httpx, dask, ...) stay quieter."""


def add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        metavar="PATH",
        default=None,
        help="TOML settings file (default: config/default.toml, or $DECI_CONFIG); "
        "DECI_<SECTION>__<KEY> environment variables override it",
    )


def load(args: argparse.Namespace):
    from service.settings import load_settings

    try:
        settings = load_settings(args.config)
    except OSError as exc:  # a folder, unreadable, ...: load_settings handles only a missing file
        raise ConfigError(f"--config {args.config}: cannot read it ({exc.strerror or exc})") from None
    from service.engine import use_kernel

    use_kernel(settings.engine.kernel)  # engine.kernel holds for every computation of the command
    return settings


def check_live_options(args: argparse.Namespace, settings: Any) -> None:
    """Refuse wrong --area, --source, --speed (and --warmup) values before anything starts.

    Called before the worker's modules are imported: a wrong value is reported at once.

    Raises
    ------
    ConfigError
        An --area that is not configured (the message lists the configured ones).
    InputError
        A --source of unknown form or with a bad option or host:port; a negative --speed or --warmup.
    """
    for name in args.area or ():
        settings.area(name)
    source = getattr(args, "source", None)
    if source is not None and source != "sim" and not source.startswith("sim:"):
        from ingest.sources import check_spec

        check_spec(source)
    if args.speed is not None and not args.speed >= 0:
        raise InputError(f"--speed must be >= 0 (0 = as fast as possible, 1 = real time); got {args.speed:g}",
                         details={"parameter": "speed"})
    if getattr(args, "warmup", 0) < 0:
        raise InputError(f"--warmup must be >= 0 minutes; got {args.warmup}", details={"parameter": "warmup"})


def positive_seconds(text: str) -> float:
    """argparse type: a number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text!r}")
    return value


# ----------------------------------------------------------------------------- logging


def add_verbosity(parser: argparse.ArgumentParser, *, top: bool = False) -> None:
    """``-v``/``-q`` (repeatable); before the subcommand (``top``) or after it, they add up."""
    prefix = "top_" if top else ""
    group = parser.add_argument_group("log output")
    group.add_argument("-v", "--verbose", dest=f"{prefix}verbose", action="count", default=0,
                       help="more log output: -v adds other libraries' INFO lines and DEBUG lines, -vv all DEBUG")
    group.add_argument("-q", "--quiet", dest=f"{prefix}quiet", action="count", default=0,
                       help="less log output: -q only warnings and errors, -qq only errors")


def log_levels(verbosity: int) -> tuple[int, int]:
    """``(project level, other libraries' level)`` for ``-v`` minus ``-q`` counts.

    ==========  ==========  ===============
    verbosity   deci        other libraries
    ==========  ==========  ===============
    <= -2       ERROR       ERROR
    -1          WARNING     WARNING
    0           INFO        WARNING
    1           DEBUG       INFO
    >= 2        DEBUG       DEBUG
    ==========  ==========  ===============
    """
    if verbosity <= -2:
        return logging.ERROR, logging.ERROR
    if verbosity == -1:
        return logging.WARNING, logging.WARNING
    if verbosity == 0:
        return logging.INFO, logging.WARNING
    if verbosity == 1:
        return logging.DEBUG, logging.INFO
    return logging.DEBUG, logging.DEBUG


def setup_logging(verbosity: int) -> None:
    """Log lines to stderr: INFO for routine progress, WARNING for what needs attention."""
    own, others = log_levels(verbosity)
    logging.basicConfig(level=others, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr, force=True)
    for name in PROJECT_LOGGERS:
        logging.getLogger(name).setLevel(own)


def uvicorn_log_level(args: argparse.Namespace) -> str:
    """uvicorn's own log level for the command's -v/-q (it configures its loggers itself)."""
    verbosity = getattr(args, "verbosity", 0)
    return {-2: "error", -1: "warning", 0: "info", 1: "info"}.get(max(-2, min(verbosity, 2)), "debug")


# ----------------------------------------------------------------------------- times

TIME_FORMS = (
    "an ISO 8601 date or time (2024-05-01, 2024-05-01T12:00, 2024-05-01T12:00:00+02:00; UTC when no "
    "offset), today or yesterday (00:00 UTC), now, or a time relative to one of these such as now-2h, "
    "now-30m, now-1d, today+6h (units s, m, h, d, w)"
)
"""What :func:`parse_time` accepts, for help texts and error messages."""

_RELATIVE = re.compile(r"^(now|today|yesterday)\s*(?:([+-])\s*(\d+(?:\.\d+)?)\s*([smhdw]))?$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def parse_time(text: str, *, option: str, now: datetime | None = None) -> datetime:
    """A command-line time as an aware UTC datetime: ISO 8601, ``today``, ``yesterday``, ``now-2h``...

    Parameters
    ----------
    text : str
        The option's value; one of the forms in :data:`TIME_FORMS`.
    option : str
        The option's name, for the error message (``--from``).
    now : datetime, optional
        The current time (aware); ``datetime.now(UTC)`` by default.

    Raises
    ------
    InputError
        Naming the option, the value and the accepted forms.

    Examples
    --------
    >>> t = datetime(2026, 12, 16, 18, 30, tzinfo=UTC)
    >>> parse_time("yesterday", option="--from", now=t).isoformat()
    '2026-12-15T00:00:00+00:00'
    >>> parse_time("now-2h", option="--from", now=t).isoformat()
    '2026-12-16T16:30:00+00:00'
    >>> parse_time("2024-05-01T12:00+02:00", option="--from").isoformat()
    '2024-05-01T10:00:00+00:00'
    """
    value = text.strip()
    now = (now or datetime.now(UTC)).astimezone(UTC)
    match = _RELATIVE.match(value.lower())
    if match:
        base, sign, amount, unit = match.groups()
        midnight = now.replace(hour=0, minute=0, second=0, microsecond=0)
        at = {"now": now, "today": midnight, "yesterday": midnight - timedelta(days=1)}[base]
        if amount is not None:
            offset = timedelta(seconds=float(amount) * _UNIT_S[unit])
            at = at - offset if sign == "-" else at + offset
        return at
    try:
        dt = datetime.fromisoformat(value[:-1] + "+00:00" if value[-1:] in ("Z", "z") else value)
    except ValueError:
        raise InputError(f"{option}: {text!r} is not a time; use {TIME_FORMS}",
                         details={"parameter": option}) from None
    return dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)


def freeze_startup_objects() -> int:
    """Collect once, then move every object alive (modules, the app) to the collector's permanent
    generation; returns how many were moved.

    Called by ``deci serve`` and ``deci run`` once the app is built, before it serves, and by
    ``deci ingest`` once its worker is built, before it reads (in a live worker's run of 348 closed
    minutes, the two full collections took 137 and 145 ms unfrozen, 3 and 5 ms frozen). A server
    process starts with some 170,000 objects tracked by the cyclic garbage collector (numpy,
    pandas, pyarrow, scipy, numba, FastAPI and pydantic's modules and types), and every full
    collection walks all of them while it holds the GIL: 178 ms each here, a stall of every
    request and of the live feed.
    Frozen objects are never walked again (nor collected: they live as long as the process
    anyway), so a full collection looks only at what was made since (:func:`gc.freeze`).
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


SERVER_MMAP_THRESHOLD = 128 << 10
"""glibc's mmap threshold in ``deci serve`` (bytes): see :func:`limit_memory_growth`."""

MALLOC_ARENAS = 2
"""glibc malloc arenas of a server process (unless ``MALLOC_ARENA_MAX`` is set): see :func:`limit_memory_growth`."""


def limit_memory_growth(n: int = MALLOC_ARENAS, *, mmap_threshold_bytes: int | None = None) -> bool:
    """Cap glibc's malloc arenas at ``n`` and take every Arrow buffer from the system allocator.

    Called by ``deci serve``, ``deci ingest`` and ``deci run`` first, before pyarrow is imported
    and before any thread starts.

    * glibc gives each thread that allocates an arena of its own, up to 8 per core; the
      API's worker threads build large transient objects (a snapshot's explanation: tens of
      thousands of Python ints) and every arena then keeps its peak, so the server's resident
      memory climbed for minutes after start (about +10 % in the 20-second load run, half of
      that with 2 arenas, which costs no measurable latency: the GIL serialises those
      allocations anyway). ``mallopt(M_ARENA_MAX)``; nothing is done when ``MALLOC_ARENA_MAX``
      is set (glibc read it) or off glibc.
    * Arrow's default pool (mimalloc in the wheels) keeps the pages of freed buffers: the live
      worker writes every stored minute's ships to Parquet, and its resident memory rose by
      50-70 MiB within an hour of a 500-ship feed, against a flat line with the system allocator,
      at no measurable cost in throughput. ``pyarrow.set_memory_pool`` alone is not enough: it
      changes the pool of pyarrow's Python calls, while the Parquet writer and reader allocate
      from Arrow's C++ default pool, which Arrow picks once, from ``ARROW_DEFAULT_MEMORY_POOL``,
      when pyarrow loads (with only the Python pool switched, the worker's RSS still rose about
      2 % per 10 minutes in the 30-minute soak: mimalloc's 1 GiB arena growing by some 25 MiB in
      2,000 simulated minutes). So the variable is set to ``system`` for this process and its
      children when pyarrow has not been imported yet, and the Python pool is switched in any
      case; nothing is done when ``ARROW_DEFAULT_MEMORY_POOL`` is set (Arrow reads it).
    * ``mmap_threshold_bytes`` (``deci serve``: :data:`SERVER_MMAP_THRESHOLD`) fixes glibc's mmap
      threshold. By default glibc raises it to the size of each large block freed, so the API's
      large short-lived bodies (a snapshot, a day of CSV: 100-500 KB) then come from the heap, whose
      high-water mark climbed in steps through the soak; with it fixed they are mapped and given back
      when freed (a 2-minute load: server RSS 357 -> 333 MiB at the end, growth over the run +9.7 % ->
      +4.5 %, the same throughput). ``mallopt(M_MMAP_THRESHOLD)``; nothing is done when
      ``MALLOC_MMAP_THRESHOLD_`` is set.

    Returns
    -------
    bool
        Whether the arena cap was set.
    """
    if not os.environ.get("ARROW_DEFAULT_MEMORY_POOL"):
        if "pyarrow" not in sys.modules:
            os.environ["ARROW_DEFAULT_MEMORY_POOL"] = "system"
        import pyarrow as pa

        pa.set_memory_pool(pa.system_memory_pool())
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    if mmap_threshold_bytes is not None and not os.environ.get("MALLOC_MMAP_THRESHOLD_"):
        m_mmap_threshold = -3  # from glibc's malloc.h
        with contextlib.suppress(AttributeError):
            libc.mallopt(m_mmap_threshold, int(mmap_threshold_bytes))
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    try:
        m_arena_max = -8  # from glibc's malloc.h
        return bool(libc.mallopt(m_arena_max, int(n)))
    except AttributeError:
        return False
