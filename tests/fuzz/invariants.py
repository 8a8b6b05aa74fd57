"""The checks made on every fuzz input, and the decoder variant that lets exceptions out.

Decoder (after :meth:`~ingest.nmea.NmeaDecoder.finish`), with ``s`` its
:class:`~ingest.nmea.DecodeStats` and ``n`` the non-blank lines fed:

* lines: ``s.lines == n == framing + s.time_lines + s.fragments`` where
  ``framing`` is the rejects ``not_ais + bad_checksum + bad_tag_block +
  malformed_sentence + orphan_fragment`` (the identity
  :class:`~ingest.nmea.DecodeStats` documents);
* messages: with ``m = s.messages - s.duplicates - sum(s.ignored) - decode_error``
  and ``c`` the content rejects (``bad_mmsi``, ``no_position``, the
  ``*_out_of_range``), ``m == s.positions + s.statics + c - t19`` where
  ``t19`` is the type 19 messages that gave both a position outcome and a
  static (known from the records with ``records=True``; otherwise only
  ``m <= positions + statics + c <= 2 m``);
* untimed records are ``no_time`` rejects unless records are kept; the frames
  hold the timed records; the per-minute counts add up to the frames and
  duplicates; every reason is a :class:`~ingest.records.Reason`;
* field warnings (a COG or heading out of range: the report is kept with the
  field null) are not rejects: one ``"kept": true`` line each in the rejects
  file, as many by reason as ``s.warnings``;
* rejects file: one JSON line per reject with the same counts by reason;
  each framing reject keeps its line as fed, each message reject its line
  or its fragments' lines joined by newlines.

Exports: ``rows == len(positions) + duplicates + rejected``, ``rejected`` is
the rejects' total by reason and the rejects file has one record for each;
``rows`` is the count of data rows the generator wrote when that is known;
the positions are valid. Only :class:`~ingest.errors.SourceError` and
:class:`~ingest.errors.InputError` may escape (as ``read_export`` documents),
and from the NMEA file reader only ``SourceError``.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ingest.errors import InputError, SourceError
from ingest.exports import iter_export
from ingest.nmea import CLASS_OF_TYPE, NmeaDecoder, iter_lines, record_to_json
from ingest.records import MMSI_MAX, MMSI_MIN, Reason, RejectCounter
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS
from tests.fuzz.export_cases import ExportCase
from tests.fuzz.nmea_cases import FileCase, NmeaCase

SOURCE = "fuzz"
VOCABULARY = frozenset(str(r) for r in Reason)
FRAMING = frozenset({"not_ais", "bad_checksum", "bad_tag_block", "malformed_sentence", "orphan_fragment"})
CONTENT = frozenset({"bad_mmsi", "no_position", "lat_out_of_range", "lon_out_of_range", "sog_out_of_range",
                     "cog_out_of_range", "heading_out_of_range"})
WARNING_REASONS = frozenset({"cog_out_of_range", "heading_out_of_range"})  # a field nulled, the report kept
DECODER_REASONS = FRAMING | CONTENT | {"decode_error", "no_time"}
EXPORT_REASONS = CONTENT | {"malformed_row", "bad_time", "not_a_vessel"}
# times must be printable dates (years 1-9999), computed here rather than taken from the code under test
MIN_TIME_MS = round(datetime(1, 1, 1, tzinfo=UTC).timestamp() * 1000)
MAX_TIME_MS = round(datetime(9999, 12, 31, 23, 59, 59, 999_000, tzinfo=UTC).timestamp() * 1000)


class InvariantError(AssertionError):
    """An input broke one of the accounting or validity rules of this module."""


def require(ok: Any, what: str, **context: Any) -> None:
    if not ok:
        details = ", ".join(f"{k}={v!r}" for k, v in context.items())
        raise InvariantError(f"{what}{': ' + details if details else ''}")


class StrictDecoder(NmeaDecoder):
    """``NmeaDecoder`` whose ``feed`` lets exceptions out instead of its last-resort catch.

    The production ``feed`` turns any exception into a ``malformed_sentence``
    reject so a worker survives; the fuzzer must see those exceptions, since
    each is a bug the catch hides (and may leave the counts half-updated).
    """

    def feed(self, line: str, receive_time_ms: int | None = None) -> None:
        self._feed(line, receive_time_ms)


class RejectsTap:
    """A :class:`RejectCounter` writing a rejects file, read back after each input.

    The file is started afresh every ``rotate_every`` inputs so a long run's
    disk use stays small.
    """

    def __init__(self, folder: Path, rotate_every: int = 2000) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.rotate_every = rotate_every
        self._uses = 0
        self._generation = 0
        self._open()

    def _open(self) -> None:
        self.path = self.folder / f"rejects-{self._generation}.jsonl"
        self.path.unlink(missing_ok=True)
        self.counter = RejectCounter(self.path)
        self._reader = self.path.open("r", encoding="utf-8")

    def start(self) -> RejectCounter:
        """The counter for the next input (a fresh file now and then)."""
        self._uses += 1
        if self._uses > self.rotate_every:
            self.close()
            self.path.unlink(missing_ok=True)
            self._generation += 1
            self._uses = 1
            self._open()
        return self.counter

    def take(self) -> list[dict[str, Any]]:
        """The reject records written since the last call."""
        self.counter.flush()
        text = self._reader.read()
        require(text == "" or text.endswith("\n"), "rejects file ends mid-record")
        return [json.loads(x) for x in text.splitlines()]

    def close(self) -> None:
        self.counter.close()
        self._reader.close()


# ---------------------------------------------------------------------- decoder


def _is_joined_lines(text: str, fed: set[str]) -> bool:
    """Whether ``text`` is fed lines joined by newlines (a multipart message's fragments)."""
    if text in fed:
        return True
    ends = {0}
    for pos in range(len(text) + 1):
        if pos not in ends:
            continue
        for line in fed:
            if text.startswith(line, pos):
                nxt = pos + len(line)
                if nxt == len(text):
                    return True
                if text[nxt] == "\n":
                    ends.add(nxt + 1)
    return False


def check_decoder(
    d: NmeaDecoder, lines: list[str], kept: list[dict[str, Any]] | None, *, full: bool = True
) -> Counter[str]:
    """Every rule of the module docstring for a finished decoder fed ``lines``; its rejects by reason.

    ``full=False`` leaves out what needs the output frames (the counts and
    the rejects file are still checked): the long run does the full check
    on a share of the inputs only, the frames cost more than the decoding.
    """
    s = d.stats
    rej = Counter(s.rejected)
    fed = sum(1 for line in lines if line.strip())

    require(set(rej) <= DECODER_REASONS, "reasons outside the decoder's vocabulary", reasons=sorted(rej))
    require(all(v > 0 for v in rej.values()), "non-positive reject counts", rejected=dict(rej))
    framing = sum(rej[r] for r in FRAMING)
    require(s.lines == fed, "lines counted != non-blank lines fed", lines=s.lines, fed=fed)
    require(s.lines == framing + s.time_lines + s.fragments, "lines != framing rejects + time lines + fragments",
            lines=s.lines, framing=framing, time_lines=s.time_lines, fragments=s.fragments)
    require(s.fragments >= s.messages, "fewer fragments than messages", fragments=s.fragments,
            messages=s.messages)
    require(all(isinstance(k, int) and k not in CLASS_OF_TYPE and 0 <= k < 64 for k in s.ignored),
            "ignored types", ignored=s.ignored)

    m = s.messages - s.duplicates - sum(s.ignored.values()) - rej["decode_error"]
    content = sum(rej[r] for r in CONTENT)
    outcomes = s.positions + s.statics + content
    if kept is not None:  # field warnings ("kept": true) are reports kept, not rejects
        warned = Counter(k["reason"] for k in kept if k.get("kept"))
        require(warned == Counter(s.warnings), "rejects file warnings != field warnings", kept=dict(warned),
                warnings=s.warnings)
        require(set(warned) <= WARNING_REASONS, "field warnings outside their reasons", warnings=sorted(warned))
        _check_kept([k for k in kept if not k.get("kept")], rej, lines)
    if not full:
        require(m <= outcomes <= 2 * m, "messages do not add up", m=m, outcomes=outcomes, stats=s)
        if not d.keep_records:
            require(rej["no_time"] == s.untimed, "untimed records are not no_time rejects",
                    untimed=s.untimed, no_time=rej["no_time"])
        return rej
    positions = d.take_positions()
    statics = d.take_statics()
    records = d.take_records() if d.keep_records else None
    minutes = d.take_minute_stats()
    if records is not None:
        require(rej["no_time"] == 0, "no_time rejects while records are kept", no_time=rej["no_time"])
        require(len(records) == s.positions + s.statics, "records != positions + statics",
                records=len(records), positions=s.positions, statics=s.statics)
        t19 = sum(1 for r in records if r["kind"] == "static" and r["msg_type"] == 19)
        require(m == outcomes - t19, "messages do not add up", m=m, outcomes=outcomes, t19=t19, stats=s)
        for r in records:
            record_to_json(r)  # a JSON line for every record (no NaN, printable times)
    else:
        require(rej["no_time"] == s.untimed, "untimed records are not no_time rejects", untimed=s.untimed,
                no_time=rej["no_time"])
        require(m <= outcomes <= 2 * m, "messages do not add up", m=m, outcomes=outcomes, stats=s)
    require(len(positions) + len(statics) == s.positions + s.statics - s.untimed,
            "frames != timed records", positions=len(positions), statics=len(statics), stats=s)
    _check_positions(positions)
    require(list(statics.columns) == list(STATIC_COLUMNS), "static columns")
    require(int(minutes["positions"].sum()) == len(positions), "minute positions != frame")
    require(int(minutes["statics"].sum()) == len(statics), "minute statics != frame")
    require(int(minutes["duplicates"].sum()) == s.duplicates, "minute duplicates != duplicates")
    require(int(minutes["rejected"].sum()) <= sum(rej.values()), "minute rejects > rejects")
    for n, text in zip(minutes["rejected"], minutes["rejects_json"], strict=True):
        require(sum(json.loads(text).values()) == n, "minute rejects_json != rejected", n=int(n), text=text)
    return rej


def _check_kept(kept: list[dict[str, Any]], rej: Counter[str], lines: list[str]) -> None:
    """The rejects file: one record per reject, by reason, each keeping the text fed."""
    require(len(kept) == sum(rej.values()), "rejects file records != rejects", kept=len(kept),
            rejects=sum(rej.values()))
    require(Counter(k["reason"] for k in kept) == rej, "rejects file reasons != counts")
    fed_lines = Counter(lines)
    framing_inputs = Counter(k["input"] for k in kept if k["reason"] in FRAMING)
    require(not framing_inputs - fed_lines, "a framing reject keeps text that was not fed",
            extra=list((framing_inputs - fed_lines).elements())[:3])
    fed_set = set(lines)
    for k in kept:
        require(k["source"] == SOURCE, "reject without its source", record=k)
        if k["reason"] not in FRAMING:
            require(isinstance(k["input"], str) and _is_joined_lines(k["input"], fed_set),
                    "a message reject does not keep its lines", record=k)


def _check_positions(p) -> None:
    require({c: str(t) for c, t in p.dtypes.items()} == POSITION_COLUMNS, "position dtypes",
            dtypes=p.dtypes.astype(str).to_dict())
    if p.empty:
        return
    lat, lon = p["lat"].to_numpy(), p["lon"].to_numpy()
    t, mmsi = p["time_ms"].to_numpy(), p["mmsi"].to_numpy()
    sog, cog, hdg = (p[c].to_numpy() for c in ("sog_knots", "cog_deg", "heading_deg"))
    with np.errstate(invalid="ignore"):
        require(np.all((lat >= -90) & (lat <= 90)) and np.all((lon >= -180) & (lon <= 180)), "position range")
        require(np.all((mmsi >= MMSI_MIN) & (mmsi <= MMSI_MAX)), "mmsi range", mmsi=mmsi[:5].tolist())
        require(np.all((t >= MIN_TIME_MS) & (t <= MAX_TIME_MS)), "time range", time_ms=t[:5].tolist())
        require(np.all(np.isnan(sog) | ((sog >= 0) & (sog < 102.3))), "sog range")
        require(np.all(np.isnan(cog) | ((cog >= 0) & (cog < 360))), "cog range")
        require(np.all(np.isnan(hdg) | ((hdg >= 0) & (hdg < 360))), "heading range")
    require(set(p["ship_class"]) <= {"A", "B"}, "ship classes", classes=sorted(set(map(str, p["ship_class"]))))
    require(set(p["nav_status"].tolist()) <= set(range(-1, 16)), "nav status range")


def run_nmea(case: NmeaCase, tap: RejectsTap | None = None, *, full: bool = True) -> Counter[str]:
    """Feed one stream to a strict decoder and check it; rejects by reason."""
    counter = tap.start() if tap is not None else RejectCounter()
    opts = case.options
    d = StrictDecoder(rejects=counter, source=SOURCE, records=bool(opts.get("records", False)),
                      trailing_epoch=bool(opts.get("trailing_epoch", False)),
                      dedup_window_s=float(opts.get("dedup_window_s", 10.0)),
                      fragment_expiry_s=float(opts.get("fragment_expiry_s", 10.0)))
    for line, rt in zip(case.lines, case.receive_ms, strict=True):
        d.feed(line, rt)
    d.finish()  # orphans are rejected here: before the rejects file is read
    return check_decoder(d, case.lines, tap.take() if tap is not None else None, full=full)


# ---------------------------------------------------------------------- files


def _write(folder: Path, suffix: str, data: bytes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"input{suffix}"
    path.write_bytes(data)
    return path


def run_nmea_file(case: FileCase, folder: Path, tap: RejectsTap | None = None) -> Counter[str]:
    """Read a log file line by line into a strict decoder; ``SourceError`` is the only allowed error."""
    path = _write(folder, case.suffix, case.data)
    counter = tap.start() if tap is not None else RejectCounter()
    d = StrictDecoder(rejects=counter, source=SOURCE, records=True)
    lines: list[str] = []
    try:
        for line in iter_lines(path):
            lines.append(line)
            d.feed(line)
    except SourceError as exc:
        require(str(exc), "an empty SourceError message")
        if tap is not None:
            tap.take()
        return Counter({"(SourceError)": 1})
    d.finish()
    if case.expected_lines is not None:
        require(len(lines) == case.expected_lines, "lines read != lines in the file", read=len(lines),
                written=case.expected_lines)
    return check_decoder(d, lines, tap.take() if tap is not None else None)


def run_export(case: ExportCase, folder: Path, tap: RejectsTap | None = None) -> Counter[str]:
    """Read one export (whole or in blocks) and check it; ``SourceError``/``InputError`` are allowed."""
    path = _write(folder, case.suffix, case.data)
    counter = tap.start() if tap is not None else RejectCounter()
    before = Counter(counter.as_dict())
    kw: dict[str, Any] = {"columns": case.columns, "rejects": counter, "source": SOURCE}
    if case.block_bytes:
        kw["block_bytes"] = case.block_bytes
    try:
        parts = list(iter_export(path, **kw))
    except (SourceError, InputError) as exc:
        require(str(exc), "an empty error message")
        if tap is not None:
            tap.take()
        return Counter({f"({type(exc).__name__})": 1})
    rows = sum(p.rows for p in parts)
    dups = sum(p.duplicates for p in parts)
    rejected = sum(p.rejected for p in parts)
    kept_rows = sum(len(p.positions) for p in parts)
    rej = Counter(counter.as_dict()) - before
    require(rows == kept_rows + rejected + dups, "rows != kept + rejected + duplicates", rows=rows,
            kept=kept_rows, rejected=rejected, duplicates=dups)
    require(sum(rej.values()) == rejected, "rejected != rejects by reason", rejected=rejected, by_reason=rej)
    require(set(rej) <= EXPORT_REASONS, "reasons outside the export vocabulary", reasons=sorted(rej))
    require(set(rej) <= VOCABULARY, "reasons outside Reason", reasons=sorted(rej))
    if case.expected_rows is not None:
        require(rows == case.expected_rows, "rows read != data rows written", read=rows,
                written=case.expected_rows)
    for p in parts:
        _check_positions(p.positions)
        require({c: str(t) for c, t in p.statics.dtypes.items()} == STATIC_COLUMNS, "static dtypes")
        lengths = p.statics["length_m"].to_numpy()
        require(np.all(np.isfinite(lengths) & (lengths > 0)), "static lengths")
    if tap is not None:
        kept = [k for k in tap.take() if not k.get("kept")]  # field warnings are reports kept
        require(len(kept) == rejected, "rejects file records != rejected", kept=len(kept), rejected=rejected)
        require(Counter(k["reason"] for k in kept) == rej, "rejects file reasons != counts")
        for k in kept:
            require(k["source"] == SOURCE and isinstance(k["input"], dict | str), "kept reject", record=k)
            if isinstance(k["input"], dict):
                require(k["input"], "a kept row without its columns", record=k)
    return rej


def clean_folder(folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)
