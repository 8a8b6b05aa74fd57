"""The Parquet half of the store: per-minute and per-ship rows as files.

Layout (hive style, readable by ``pyarrow.dataset.dataset(path, partitioning="hive")``)::

    <root>/_deci_meta.json                                  {"schema_version": N}
    <root>/minutes/area=<area>/month=<YYYY-MM>/<YYYY-MM-DD>.parquet
    <root>/ships/area=<area>/month=<YYYY-MM>/<YYYY-MM-DD>.parquet

``month`` and the file's day are the UTC month and day of the rows' minutes
(the local-time columns are inside the files). One file holds one area's UTC
day, sorted by key, one row per key. The ``area`` column is also stored in
the file, so a single file describes itself.

Writes are atomic and idempotent: the rows for a day are merged with the
day's file by key (a new row replaces an old one with the same key), written
to a hidden temporary file in the same folder, flushed to disk and moved over
the old file with :func:`os.replace`. A reader opens either the old or the new
file, never a partial one, and day files are never deleted, so a listed day
file can always be opened. Writers of one (table, area) are serialised by an
advisory file lock, so two processes never lose each other's rows. A
temporary file left by a writer killed before its rename (hidden, so no reader
lists it) is removed by the next write of its day.

A day written a few minutes at a time (the live worker) would be read and
rewritten whole by every write: the time and the memory of each write would
grow with the day (a day of a busy strait's ships is 700,000 rows). So once a
day file holds ``part_after_rows`` rows, a write adds its rows as a part file
beside it, ``<YYYY-MM-DD>.part-<seq>.parquet`` (its own rows only, sorted by
key). Parts are merged in levels, so that no write pays for the whole day:
the newest ``max_parts`` parts of one write each become one part of level 1,
``<YYYY-MM-DD>.part-<seq>.l1.parquet`` (the newest one's ``seq``), and once
``max_parts`` parts of the top level (``part_levels - 1``) have gathered, the
day file and every part are folded into a new day file (with the defaults,
one write in 256 rewrites the day; it used to be one in 16, which at the end
of a live day took 170-250 ms of that minute's close). Merges and folds are
streamed a row group at a time when the files hold ascending, disjoint minutes
(the live worker's case; memory stays at a row group), else merged in memory
by key; the new file is in place before the files it replaces are deleted. A reader
reads a day file and its parts in that order and keeps the last row of each
key; a part that vanished while it read (folded meanwhile) makes it read the
day again. A reader of the dataset as a whole (``pyarrow.dataset``) sees the
parts as more rows of the day; a key is in two files only when a minute was
written twice (a restart computing it again), and the part holds the newer row.

A day file that cannot be read back as this schema (truncated, random bytes,
another program's file, a foreign schema) is never deleted and never merged:
a write of that day rebuilds the day from the rows the ``recover`` callable
gives (the store passes the day's SQL rows) merged with the new ones, keeps
the unreadable bytes as
``<root>/_corrupt/<table>/area=<area>/month=<YYYY-MM>/<YYYY-MM-DD>.parquet.corrupt-<UTC time>``
(a hard link made before the new file replaces it; the ``_`` keeps it out of
dataset readers) and logs an error naming both paths. A read of such a file
raises :class:`~ingest.errors.StoreError` (kind ``corrupt_parquet``) naming
the file and the fix.

A day file written before the data-quality columns ``n_no_length`` and
``n_no_interval`` (``ADDED_COLUMNS``) reads them as 0, as SQL rows migrated from
version 3 do: 0 there means "not counted", not "every ship had a length". The
next write of that day rewrites the file with the columns (old rows keep 0).

NaN and nulls, as in SQL: a NaN in a nullable float column is stored as a
Parquet null and read back as NaN; ``+inf``/``-inf`` are stored as they are;
a null string is a null and reads back as ``None``. Columns that must be known
are non-nullable fields of the schema.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ingest.errors import ConfigError, StoreError
from service.store.schema import KEYS, MINUTE_COLUMNS, SCHEMA_VERSION, SHIP_COLUMNS, utc_timestamp

_TS = pa.timestamp("us", tz="UTC")

MINUTES_SCHEMA = pa.schema(
    [
        pa.field("area", pa.string(), nullable=False),
        pa.field("minute", _TS, nullable=False),
        pa.field("deci", pa.float64(), nullable=False),
        pa.field("ln_deci", pa.float64(), nullable=False),
        pa.field("n_ships", pa.int64(), nullable=False),
        pa.field("n_moving", pa.int64(), nullable=False),
        pa.field("n_no_length", pa.int64(), nullable=False),
        pa.field("n_no_interval", pa.int64(), nullable=False),
        pa.field("coord_mode", pa.string(), nullable=False),
        pa.field("local_month", pa.string(), nullable=False),
        pa.field("local_date", pa.string(), nullable=False),
        pa.field("local_hour", pa.int64(), nullable=False),
    ]
)
"""The per-minute file schema (the columns of the SQL ``minutes`` table)."""

ADDED_COLUMNS: dict[str, dict[str, int]] = {"minutes": {"n_no_length": 0, "n_no_interval": 0}}
"""Columns a day file written before them lacks, and the value they read as: 0, like the rows of a
SQL store migrated from version 3 (``ALTER TABLE ... DEFAULT 0``); 0 there means "not counted"."""

SHIPS_SCHEMA = pa.schema(
    [
        pa.field("area", pa.string(), nullable=False),
        pa.field("minute", _TS, nullable=False),
        pa.field("mmsi", pa.int64(), nullable=False),
        pa.field("lon", pa.float64(), nullable=False),
        pa.field("lat", pa.float64(), nullable=False),
        pa.field("x_deg", pa.float64(), nullable=False),
        pa.field("y_deg", pa.float64(), nullable=False),
        pa.field("sog_knots", pa.float64()),  # NaN = unknown
        pa.field("ship_class", pa.string()),  # null = unknown
        pa.field("length_m", pa.float64()),
        pa.field("interval_s", pa.float64()),
        pa.field("d_min_deg", pa.float64()),
        pa.field("radius_deg", pa.float64(), nullable=False),
        pa.field("k", pa.int64(), nullable=False),
        pa.field("entropy", pa.float64(), nullable=False),
        pa.field("deci", pa.float64(), nullable=False),
    ]
)
"""The per-ship file schema (the columns of the SQL ``ships`` table)."""

SCHEMAS: dict[str, pa.Schema] = {"minutes": MINUTES_SCHEMA, "ships": SHIPS_SCHEMA}

DICTIONARY_COLUMNS: dict[str, list[str]] = {
    "minutes": ["area", "coord_mode", "local_month", "local_date", "local_hour"],
    "ships": ["area", "ship_class", "mmsi", "k"],
}
"""Columns written dictionary-encoded: strings and small integer sets. The measured floats are
nearly all distinct, so a dictionary for them only costs a failed try per page (files written
with it were 3x slower to write and a quarter larger)."""

STATISTICS_COLUMNS: dict[str, list[str]] = {"minutes": ["area", "minute"], "ships": ["area", "minute", "mmsi"]}
"""Columns whose min/max statistics the files carry: the key, what a reader filters on (the float
columns' statistics cost a quarter of the write and no reader of the dataset uses them)."""
DTYPES: dict[str, dict[str, str]] = {"minutes": MINUTE_COLUMNS, "ships": SHIP_COLUMNS}

_DAY_NS = 86_400 * 10**9
PART_AFTER_ROWS = 20_000
"""Rows a day file holds before writes to its day become part files (see the module docstring)."""
MAX_PARTS = 16
"""Part files of one level that are merged into one of the next level (see the module docstring)."""
PART_LEVELS = 2
"""Levels of part files: ``MAX_PARTS`` parts of one write each make one part of level 1, and
``MAX_PARTS`` of those are folded into the day file (see the module docstring)."""
FOLD_ROW_GROUP_ROWS = 131_072
"""Rows per row group of a day file written by a streamed fold (the memory a fold holds)."""
READ_ATTEMPTS = 3
"""Reads of a day whose part files keep vanishing under the reader (folded by a writer each time)."""
WRITE_THREADS = 2
"""Day files of one write written at once (Arrow compresses and the disk flushes without the GIL)."""
_META = "_deci_meta.json"
CORRUPT_DIR = "_corrupt"
"""Folder under the dataset root where unreadable day files are moved (never deleted)."""

log = logging.getLogger("deci.store")

Recover = Callable[[str, str, pd.Timestamp, pd.Timestamp], pd.DataFrame]
"""``recover(table, area, day_start, day_end)``: the rows of a day whose file was unreadable."""


class CorruptFile(Exception):
    """A day file that is not a readable file of its table's schema (internal to this module)."""


class ParquetStore:
    """Per-minute and per-ship rows under one folder (see the module docstring).

    Parameters
    ----------
    root : path-like
        The dataset folder (``<data_dir>/parquet``); created when ``create``.
    create : bool
        Create the folder and its version file when they do not exist.
    compression : str
        Parquet codec of the files.
    recover : callable, optional
        Rows of a day whose file is unreadable (see :data:`Recover`); without it such a
        day is rebuilt from the new rows only (the broken file is still kept aside).
    part_after_rows, max_parts : int
        Rows of a day file from which a write of its day adds a part file, and the number of
        parts folded into the day file (see the module docstring).

    Raises
    ------
    ConfigError
        When the folder holds a dataset of another schema version, or is
        missing and ``create`` is false.
    """

    def __init__(
        self, root: str | os.PathLike[str], *, create: bool = True, compression: str = "zstd",
        recover: Recover | None = None, part_after_rows: int = PART_AFTER_ROWS, max_parts: int = MAX_PARTS,
        part_levels: int = PART_LEVELS,
    ) -> None:
        self.root = Path(root)
        self.compression = compression
        self.recover = recover
        self.part_after_rows = int(part_after_rows)
        self.max_parts = max(1, int(max_parts))
        self.part_levels = max(1, int(part_levels))
        self.quarantined: list[tuple[Path, Path]] = []
        """``(original, moved to)`` of every unreadable file this store moved aside."""
        self._check_version(create)

    # ------------------------------------------------------------------ version

    def _check_version(self, create: bool) -> None:
        meta = self.root / _META
        if meta.is_file():
            try:
                found = json.loads(meta.read_text(encoding="utf-8")).get("schema_version")
            except (ValueError, AttributeError):
                found = None
            if found != SCHEMA_VERSION:
                raise ConfigError(
                    f"Parquet dataset {self.root} has schema version {found!r}, this program needs "
                    f"{SCHEMA_VERSION}: set store.data_dir to a new empty folder (it is created on start), "
                    f"or migrate the dataset to version {SCHEMA_VERSION}",
                    details={"found": found, "expected": SCHEMA_VERSION},
                )
            return
        if not create:
            raise ConfigError(
                f"no DECI Parquet dataset at {self.root}: check store.data_dir, or open with create=True"
            )
        if self.root.is_dir() and any(p.name in SCHEMAS for p in self.root.iterdir()):
            raise ConfigError(
                f"Parquet dataset {self.root} has no {_META}: it is not a DECI dataset of version "
                f"{SCHEMA_VERSION}; set store.data_dir to a new empty folder"
            )
        self.root.mkdir(parents=True, exist_ok=True)
        _atomic_write_bytes(meta, json.dumps({"schema_version": SCHEMA_VERSION}).encode())

    # ------------------------------------------------------------------ writes

    def write(self, table: str, frame: pd.DataFrame) -> None:
        """Upsert the rows of ``frame`` (columns of ``table``) into their day files.

        Parameters
        ----------
        table : {"minutes", "ships"}
        frame : DataFrame
            Rows with the stored columns (see ``DTYPES[table]``), any order,
            any number of areas and days; a later row with the same key wins.
        """
        if frame.empty:
            return
        schema = SCHEMAS[table]
        minute_ns = _utc_ns(frame["minute"])
        day = minute_ns // _DAY_NS
        area_codes, areas = pd.factorize(frame["area"], sort=True)
        rel_day = day - day.min()
        group = area_codes.astype(np.int64) * (rel_day.max() + 1) + rel_day
        order = np.argsort(group, kind="stable")
        bounds = np.flatnonzero(np.diff(group[order])) + 1
        pieces = np.split(order, bounds)
        by_area: dict[int, list[np.ndarray]] = {}
        for rows in pieces:
            by_area.setdefault(int(area_codes[rows[0]]), []).append(rows)
        data = pa.Table.from_pandas(frame[list(schema.names)], schema=schema, preserve_index=False)
        in_order = bool((order == np.arange(len(order))).all())  # rows already grouped: slices, no copies
        for code, groups in by_area.items():
            area = str(areas[code])
            days = [
                (self._day_path(table, area, pd.Timestamp(int(day[rows[0]]) * _DAY_NS, tz="UTC")),
                 data.slice(int(rows[0]), len(rows)) if in_order else data.take(rows))
                for rows in groups
            ]
            with self._lock(table, area):
                if len(days) == 1:
                    self._merge_day(table, *days[0])
                    continue
                # Day files are independent: one is compressed while another waits for its fsync.
                with ThreadPoolExecutor(max_workers=WRITE_THREADS, thread_name_prefix="deci-parquet") as pool:
                    for done in [pool.submit(self._merge_day, table, path, part) for path, part in days]:
                        done.result()  # the first failure is raised (the others finish or fail on their own)

    def _merge_day(self, table: str, path: Path, new: pa.Table) -> None:
        parts = _parts_of(path)
        if parts or (self.part_after_rows > 0 and (_num_rows(path) or 0) >= self.part_after_rows):
            self._remove_stale(path)
            seq = _seq(path, parts[-1]) + 1 if parts else 1
            self._write_file(path.with_name(_part_name(path, seq)), new.take(_last_per_key(new, KEYS[table])), table)
            self._compact(table, path)
            return
        self._rebuild(table, path, [], new)

    def _compact(self, table: str, path: Path) -> None:
        """Merge the newest ``max_parts`` parts of one level into a part of the next; fold the top level's.

        Each merge reads and writes only the parts it merges (a write's rows times ``max_parts`` to
        the level), so a write stays cheap however large the day file has grown; the day file is
        rewritten once per ``max_parts ** part_levels`` writes.
        """
        for level in range(self.part_levels):
            parts = _parts_of(path)
            run = _newest_run(parts, level)
            if len(run) < self.max_parts:
                return
            if level + 1 == self.part_levels:
                self._fold(table, path, parts)
                return
            try:
                self._merge_parts(table, path, run, level + 1)
            except CorruptFile:  # the in-memory rebuild keeps the unreadable file aside and recovers its rows
                self._rebuild(table, path, parts, None)
                return

    def _merge_parts(self, table: str, path: Path, run: list[Path], level: int) -> None:
        """``run`` (parts, oldest first) as one part of ``level`` that takes the newest one's place.

        It is named with the newest one's sequence number, so it sorts after every older part and
        before the next write's; until ``run`` is deleted a reader sees its rows twice, the same
        rows, and keeps one of each key either way.
        """
        merged = path.with_name(_part_name(path, _seq(path, run[-1]), level=level))
        if _ascending_disjoint(run):
            self._write_streamed(merged, run, table)
        else:  # a minute written again (a restart): merged by key, the newest row of each
            data = pa.concat_tables([read_day(f, table) for f in run])
            self._write_file(merged, data.take(_last_per_key(data, KEYS[table])), table)
        for f in run:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()

    def _rebuild(self, table: str, path: Path, parts: list[Path], new: pa.Table | None) -> None:
        """The day file ``path`` as its merge with ``parts`` and ``new`` by key, in memory; then the parts go.

        An unreadable day file (or part) is kept aside and its rows come from ``recover``.
        """
        broken: list[tuple[Path, str]] = []
        tables = []
        for f in [path, *parts]:
            if not f.exists():
                continue
            try:
                tables.append(read_day(f, table))
            except CorruptFile as exc:
                broken.append((f, str(exc)))
        if new is not None:
            tables.append(new)
        if broken:
            tables.insert(0, self._recovered_rows(table, path))
        data = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
        merged = data.take(_last_per_key(data, KEYS[table]))
        path.parent.mkdir(parents=True, exist_ok=True)
        self._remove_stale(path)

        def aside() -> None:
            # Kept under a second name before the new file takes the day's name: at every
            # moment the unreadable bytes exist somewhere, and a failure before this point
            # leaves the file in place for the next try.
            for f, why in broken:
                self._set_aside(table, f, why, merged.num_rows)

        self._write_file(path, merged, table, before_replace=aside)
        for f in parts:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()

    def _fold(self, table: str, path: Path, parts: list[Path]) -> None:
        """Fold ``parts`` into the day file ``path``: streamed when the files hold ascending, disjoint
        minutes, else :meth:`_rebuild`. The new day file replaces the old one before the parts go."""
        files = [f for f in [path, *parts] if f.exists()]
        try:
            if _ascending_disjoint(files):
                self._write_streamed(path, files, table)
                for f in parts:
                    with contextlib.suppress(FileNotFoundError):
                        f.unlink()
                return
        except CorruptFile:
            pass  # the in-memory rebuild keeps the unreadable file aside and recovers its rows
        self._rebuild(table, path, parts, None)

    def _write_streamed(self, path: Path, files: list[Path], table: str) -> None:
        """``files`` (whose rows are in key order one after the other) as one day file, a row group at a time."""
        schema = SCHEMAS[table]
        with _atomic_file(path) as fh, pq.ParquetWriter(fh, schema, compression=self.compression,
                                                        use_dictionary=DICTIONARY_COLUMNS[table],
                                                        write_statistics=STATISTICS_COLUMNS[table]) as writer:
            waiting: list[pa.Table] = []
            rows = 0
            for f in files:
                for piece in _row_groups(f, table):
                    waiting.append(piece)
                    rows += piece.num_rows
                    if rows >= FOLD_ROW_GROUP_ROWS:
                        writer.write_table(pa.concat_tables(waiting), row_group_size=FOLD_ROW_GROUP_ROWS)
                        waiting, rows = [], 0
            if waiting:
                writer.write_table(pa.concat_tables(waiting), row_group_size=FOLD_ROW_GROUP_ROWS)

    def _write_file(self, path: Path, data: pa.Table, table: str,
                    before_replace: Callable[[], None] | None = None) -> None:
        """``data`` as the file ``path``: a hidden temporary file, flushed, then renamed over it."""
        path.parent.mkdir(parents=True, exist_ok=True)
        with _atomic_file(path, before_replace=before_replace) as fh:
            pq.write_table(data, fh, compression=self.compression, use_dictionary=DICTIONARY_COLUMNS[table],
                           write_statistics=STATISTICS_COLUMNS[table])

    @staticmethod
    def _remove_stale(path: Path) -> None:
        # Writers of this (table, area) hold its lock, so a temporary file of this day found now
        # was left by a writer that was killed (SIGKILL, power loss) before its rename: remove it.
        if not path.parent.is_dir():
            return
        for stale in path.parent.glob(f".{path.stem}.*.tmp"):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()

    def _recovered_rows(self, table: str, path: Path) -> pa.Table:
        """The rows of an unreadable file's day (``path``'s) from ``recover`` (none without it)."""
        if self.recover is None:
            return SCHEMAS[table].empty_table()
        day_start = pd.Timestamp(path.name[:10], tz="UTC")
        area = path.parent.parent.name.removeprefix("area=")
        frame = self.recover(table, area, day_start, day_start + pd.Timedelta(days=1))
        return pa.Table.from_pandas(frame[list(SCHEMAS[table].names)], schema=SCHEMAS[table],
                                    preserve_index=False)

    def _set_aside(self, table: str, path: Path, why: str, n_rows: int) -> None:
        rel = path.relative_to(self.root)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        aside = self.root / CORRUPT_DIR / rel.parent / f"{rel.name}.corrupt-{stamp}"
        aside.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(path, aside)
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EXDEV, errno.EMLINK, errno.ENOTSUP):
                raise
            shutil.copy2(path, aside)  # a file system without hard links
        self.quarantined.append((path, aside))
        source = "the SQL store's rows" if self.recover is not None else "the new rows only (no recovery source)"
        log.error(
            "Parquet file %s is not a readable DECI %s file (%s): kept it as %s (not deleted) and rebuilt "
            "the day from %s plus the new rows (%d rows); inspect the kept file and delete it when nothing "
            "in it is needed", path, table, why, aside, source, n_rows)

    @contextlib.contextmanager
    def _lock(self, table: str, area: str) -> Iterator[None]:
        locks = self.root / ".locks"
        locks.mkdir(exist_ok=True)
        with open(locks / f"{table}-{area}.lock", "a+b") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    def _day_path(self, table: str, area: str, day_start: pd.Timestamp) -> Path:
        return (
            self.root
            / table
            / f"area={area}"
            / f"month={day_start:%Y-%m}"
            / f"{day_start:%Y-%m-%d}.parquet"
        )

    # ------------------------------------------------------------------ reads

    def read(
        self,
        table: str,
        area: str,
        start: datetime | None = None,
        end: datetime | None = None,
        columns: Sequence[str] | None = None,
    ) -> pd.DataFrame:
        """Rows of one area with ``start <= minute < end`` (either bound optional), sorted by key;
        only ``columns`` (of the table's) when given."""
        lo, hi = utc_timestamp(start), utc_timestamp(end)
        tables = []
        for day in self._files(table, area, lo, hi):
            data = self._read_day_files(table, day, columns)
            if data is not None:
                tables.append(data)
        if not tables:
            empty = SCHEMAS[table].empty_table()
            return _to_frame(empty if columns is None else empty.select(list(columns)), table)
        data = pa.concat_tables(tables)
        minute = data["minute"].cast(pa.int64()).to_numpy()
        keep = np.ones(len(minute), dtype=bool)
        if lo is not None:
            keep &= minute >= lo.value // 1000
        if hi is not None:
            keep &= minute < hi.value // 1000
        if not keep.all():
            data = data.filter(pa.array(keep))
        if columns is not None:
            data = data.select(list(columns))
        return _to_frame(data, table)

    def _read_day_files(self, table: str, files: list[Path], columns: Sequence[str] | None) -> pa.Table | None:
        """A day's file and parts (``files``, in that order) as one table, the last row of each key kept."""
        keyed = None if columns is None else list(dict.fromkeys([*KEYS[table], *columns]))
        for attempt in range(READ_ATTEMPTS):
            tables = []
            vanished = False
            for i, path in enumerate(files):
                try:
                    tables.append(read_day(path, table, keyed))
                except FileNotFoundError:  # never deleted by us; moved aside, or removed by hand
                    vanished = vanished or i > 0  # a part: folded into the day file meanwhile
                    continue
                except CorruptFile as exc:
                    raise StoreError(
                        f"Parquet file {path} is not a readable DECI {table} file ({exc}); move it out of "
                        f"the dataset (to {self.root / CORRUPT_DIR}) and rerun deci backfill for that day, or "
                        "let the next live write of that day move it aside and rebuild it from SQL",
                        kind="corrupt_parquet", details={"where": str(path)},
                    ) from None
            if vanished and attempt + 1 < READ_ATTEMPTS:
                files = _day_files(files[0])
                continue
            if not tables:
                return None
            data = tables[0]
            if len(tables) > 1:  # a day file and its parts: the last row of each key
                data = pa.concat_tables(tables)
                data = data.take(_last_per_key(data, KEYS[table]))
            return data if columns is None else data.select([c for c in data.column_names if c in {"minute", *columns}])
        return None  # not reached: the last attempt returns

    def _files(
        self, table: str, area: str, lo: pd.Timestamp | None, hi: pd.Timestamp | None
    ) -> list[list[Path]]:
        """Each day's file and part files (in that order) of ``area`` between ``lo`` and ``hi``."""
        base = self.root / table / f"area={area}"
        if not base.is_dir():
            return []
        lo_day = None if lo is None else f"{lo:%Y-%m-%d}"
        hi_day = None if hi is None else f"{hi:%Y-%m-%d}"
        out: dict[str, list[Path]] = {}
        for month_dir in sorted(base.glob("month=*")):
            month = month_dir.name.removeprefix("month=")
            if (lo_day and month < lo_day[:7]) or (hi_day and month > hi_day[:7]):
                continue
            for path in sorted(month_dir.glob("[0-9]*.parquet")):
                name = path.name[:10]
                if (lo_day and name < lo_day) or (hi_day and name > hi_day):
                    continue
                out.setdefault(name, [month_dir / f"{name}.parquet"])
                if path.name != f"{name}.parquet":
                    out[name].append(path)
        return list(out.values())


def _day_files(path: Path) -> list[Path]:
    """The day file ``path`` and its part files, in that order."""
    return [path, *_parts_of(path)]


def _parts_of(path: Path) -> list[Path]:
    """The part files of the day file ``path``, oldest first."""
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f"{path.stem}.part-*.parquet"))


def _seq(path: Path, part: Path) -> int:
    """The sequence number of a part file of the day file ``path``."""
    return int(part.name[len(path.stem) + len(".part-"):].split(".")[0])


def _level(part: Path) -> int:
    """The level of a part file: 0 for one write's rows (``.part-<seq>.parquet``), ``N`` for
    ``.part-<seq>.l<N>.parquet`` (see :meth:`ParquetStore._compact`)."""
    middle = part.name.split(".")[-2]
    return int(middle[1:]) if middle[:1] == "l" and middle[1:].isdigit() else 0


def _newest_run(parts: list[Path], level: int) -> list[Path]:
    """The newest parts of ``parts`` (oldest first) that are all of ``level``, oldest first."""
    n = 0
    while n < len(parts) and _level(parts[-1 - n]) == level:
        n += 1
    return parts[len(parts) - n:]


def _part_name(path: Path, seq: int, *, level: int = 0) -> str:
    """The name of the part file of sequence ``seq`` and ``level`` of the day file ``path``."""
    return f"{path.stem}.part-{seq:06d}{f'.l{level}' if level else ''}.parquet"


def _ascending_disjoint(files: list[Path]) -> bool:
    """Whether ``files`` hold ascending, disjoint minutes one after the other (by their statistics):
    they can then be streamed into one file a row group at a time.

    Raises
    ------
    CorruptFile
        A footer is unreadable (see :func:`_minute_range`).
    """
    ranges = [r for r in (_minute_range(f) for f in files) if r is not None]
    return all(a[1] < b[0] for a, b in zip(ranges, ranges[1:], strict=False))


def _num_rows(path: Path) -> int | None:
    """Rows of a Parquet file from its footer; None when it is missing or unreadable."""
    try:
        return int(pq.read_metadata(path).num_rows)
    except (OSError, pa.ArrowException, ValueError):
        return None


def _minute_range(path: Path) -> tuple[int, int] | None:
    """``(min, max)`` of the ``minute`` column from the file's statistics (None: no rows).

    Raises
    ------
    CorruptFile
        The footer is unreadable or carries no statistics for ``minute``.
    """
    try:
        meta = pq.read_metadata(path)
        col = meta.schema.to_arrow_schema().get_field_index("minute")
        lows, highs = [], []
        for i in range(meta.num_row_groups):
            group = meta.row_group(i)
            if group.num_rows == 0:
                continue
            stats = group.column(col).statistics
            if stats is None or not stats.has_min_max:
                raise CorruptFile("no statistics for minute")
            lows.append(pd.Timestamp(stats.min).value)
            highs.append(pd.Timestamp(stats.max).value)
    except CorruptFile:
        raise
    except (OSError, pa.ArrowException, ValueError) as exc:
        raise CorruptFile(_first_line(exc)) from exc
    return (min(lows), max(highs)) if lows else None


def _row_groups(path: Path, table: str) -> Iterator[pa.Table]:
    """The row groups of a day or part file, each as ``SCHEMAS[table]`` (see :func:`read_day`)."""
    try:
        pf = pq.ParquetFile(path)
        for i in range(pf.num_row_groups):
            yield _conform(pf.read_row_group(i, columns=_present(pf, SCHEMAS[table], table)), SCHEMAS[table], table)
    except CorruptFile:
        raise
    except (OSError, pa.ArrowException, ValueError, TypeError) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise
        raise CorruptFile(_first_line(exc)) from exc


def _present(pf: pq.ParquetFile, schema: pa.Schema, table: str) -> list[str]:
    """The columns of ``schema`` the file holds; missing ones must be ``ADDED_COLUMNS`` of ``table``."""
    found = pf.schema_arrow
    added = ADDED_COLUMNS.get(table, {})
    missing = [name for name in schema.names if found.get_field_index(name) < 0]
    if [name for name in missing if name not in added]:
        raise CorruptFile(f"foreign schema: no column {', '.join(missing)}")
    return [name for name in schema.names if name not in missing]


def _conform(data: pa.Table, schema: pa.Schema, table: str) -> pa.Table:
    """``data`` as ``schema``: missing ``ADDED_COLUMNS`` filled, cast; nulls where forbidden are corrupt."""
    added = ADDED_COLUMNS.get(table, {})
    for name in schema.names:
        if data.schema.get_field_index(name) < 0:  # written before the column existed: its ADDED_COLUMNS value
            data = data.append_column(name, pa.array(np.full(data.num_rows, added[name]),
                                                     type=schema.field(name).type))
    nulls = [f.name for f in schema if not f.nullable and data[f.name].null_count]
    if nulls:
        raise CorruptFile(f"nulls in column {', '.join(nulls)}")
    return data.select(schema.names).cast(schema)


def read_day(path: Path, table: str, columns: Sequence[str] | None = None) -> pa.Table:
    """One day file as ``SCHEMAS[table]`` (only ``columns`` and ``minute`` of it when given).

    Raises
    ------
    CorruptFile
        The file is not Parquet, is truncated, lacks a column of the schema, holds a column
        that cannot be cast to it, or has nulls where the schema forbids them.
    OSError
        The disk or the OS failed (with an ``errno``); not a fault of the file.
    """
    schema = SCHEMAS[table]
    if columns is not None:
        wanted = {"minute", *columns}
        schema = pa.schema([f for f in schema if f.name in wanted])
    try:
        pf = pq.ParquetFile(path)
        return _conform(pf.read(columns=_present(pf, schema, table)), schema, table)
    except CorruptFile:
        raise
    except OSError as exc:
        if exc.errno is not None:
            raise
        raise CorruptFile(_first_line(exc)) from exc
    except (pa.ArrowException, ValueError, TypeError) as exc:
        raise CorruptFile(_first_line(exc)) from exc


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:200]}"


def _to_frame(data: pa.Table, table: str) -> pd.DataFrame:
    frame = data.to_pandas(types_mapper=None, timestamp_as_object=False)
    if "minute" in frame.columns:
        frame["minute"] = frame["minute"].astype("datetime64[ns, UTC]")
    for name, dtype in DTYPES[table].items():
        if name not in frame.columns:
            continue
        if dtype == "object":
            frame[name] = frame[name].astype(object).where(frame[name].notna(), None)
        elif str(frame[name].dtype) != dtype:
            frame[name] = frame[name].astype(dtype)
    return frame.reset_index(drop=True)


def _utc_ns(minute: pd.Series) -> np.ndarray:
    """Unix nanoseconds of a ``datetime64[ns, UTC]`` column."""
    ns: np.ndarray = minute.astype("datetime64[ns, UTC]").array.asi8
    return ns


def _last_per_key(data: pa.Table, key: tuple[str, ...]) -> np.ndarray:
    """Row positions that keep the last row of each key, in key order.

    Rows already in strictly increasing key order (a new day file, written in key order) are kept
    as they are without a sort; a key column holding one value (the file's area) is left out.
    """
    n = data.num_rows
    cols = []
    for name in key:
        col = data[name]
        if pa.types.is_timestamp(col.type):
            cols.append(col.cast(pa.int64()).to_numpy())
        elif pa.types.is_integer(col.type):
            cols.append(col.to_numpy())
        elif n and pc.count_distinct(col).as_py() == 1:
            continue  # one value: it orders nothing
        else:  # strings: codes in sorted order
            cols.append(pd.factorize(col.to_numpy(zero_copy_only=False), sort=True)[0])
    position = np.arange(n)
    if n > 1 and cols:
        ascending = np.zeros(n - 1, dtype=bool)  # row i+1's key > row i's
        tied = np.ones(n - 1, dtype=bool)  # equal so far
        for c in cols:
            ascending |= tied & (c[1:] > c[:-1])
            tied &= c[1:] == c[:-1]
        if ascending.all():
            return position
    order = np.lexsort([position, *reversed(cols)])
    last = np.ones(n, dtype=bool)
    if n > 1:
        same_as_next = np.ones(n - 1, dtype=bool)
        for c in cols:
            sc = c[order]
            same_as_next &= sc[1:] == sc[:-1]
        last[:-1] = ~same_as_next
    kept: np.ndarray = order[last]
    return kept


@contextlib.contextmanager
def _atomic_file(path: Path, *, before_replace: Callable[[], None] | None = None) -> Iterator[IO[bytes]]:
    """A hidden temporary file beside ``path`` to write; flushed to disk and renamed over ``path`` when
    the block ends without an error (``before_replace`` runs just before the rename), removed otherwise."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if before_replace is not None:
            before_replace()
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    with _atomic_file(path) as fh:
        fh.write(data)
