"""Coverage-guided fuzzing with atheris (libFuzzer) over ``NmeaDecoder.feed`` and the CSV reader.

``python -m tests.fuzz.atheris_fuzz nmea -runs=100000`` (or ``csv``); other
arguments go to libFuzzer (``-max_total_time=60``, ``-artifact_prefix=DIR/``).
The seed corpus is made from the simulator (:mod:`tests.fuzz.corpus`) in a
temporary folder; only the ``ingest`` package is instrumented. Each input is
checked with :mod:`tests.fuzz.invariants`; an exception or a broken
invariant is a crash, which libFuzzer writes to the artifact prefix.
"""

from __future__ import annotations

import random
import sys
import tempfile
import warnings
from pathlib import Path

import atheris

with atheris.instrument_imports(include=["ingest"]):
    import ingest.exports  # noqa: F401  (instrumented before the checks import it)
    import ingest.nmea  # noqa: F401
    import ingest.records  # noqa: F401

from tests.fuzz import corpus, invariants  # noqa: E402
from tests.fuzz.draw import RandomDraw  # noqa: E402
from tests.fuzz.export_cases import ExportCase, export_case  # noqa: E402

_WORK = Path(tempfile.mkdtemp(prefix="deci-atheris-"))


def nmea_input(data: bytes) -> None:
    """Bytes as lines (UTF-8, split at LF) into a strict decoder; the decoder's invariants."""
    fdp = atheris.FuzzedDataProvider(data)
    records = fdp.ConsumeBool()
    receive = fdp.ConsumeIntInRange(0, 2**41) if fdp.ConsumeBool() else None
    text = fdp.ConsumeUnicodeNoSurrogates(len(data))
    lines = text.split("\n")
    d = invariants.StrictDecoder(records=records, source=invariants.SOURCE)
    for line in lines:
        d.feed(line, receive)
    d.finish()
    invariants.check_decoder(d, lines, None)


def csv_input(data: bytes) -> None:
    """Bytes as a CSV file (a NOAA header when they lack one); the export invariants."""
    if not data.startswith((b"MMSI", b"mmsi", b"# Timestamp", b"Time", b"timestamp")):
        data = b"MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,TransceiverClass,Length\n" + data
    invariants.run_export(ExportCase(".csv", data), _WORK / "input")


def _seed_corpus(target: str, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if target == "nmea":
        lines = [line for _t, line in corpus.simulated_lines()[:400]]
        for k in range(0, len(lines), 8):
            (folder / f"seed{k}").write_bytes(b"\x00\x00" + "\n".join(lines[k : k + 8]).encode())
    else:
        for k in range(40):
            case = export_case(RandomDraw(random.Random(k)))
            if case.suffix == ".csv":
                (folder / f"seed{k}").write_bytes(case.data)


def main(argv: list[str]) -> None:
    if len(argv) < 2 or argv[1] not in ("nmea", "csv"):
        raise SystemExit("usage: python -m tests.fuzz.atheris_fuzz {nmea|csv} [libFuzzer options]")
    target = argv[1]
    seeds = _WORK / f"corpus-{target}"
    _seed_corpus(target, seeds)
    warnings.simplefilter("error")
    one = nmea_input if target == "nmea" else csv_input
    atheris.Setup([argv[0], *argv[2:], str(seeds)], one)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv)
