"""Decode throughput: ``ingest.nmea.NmeaDecoder``'s two decoders next to pyais's bare decode loop.

A large NMEA file (tag-blocked sentences from ``ingest.simulate``, or, when
the simulator is missing or fails, the real corpora's sentences replicated
with fresh leading epochs) is written to a temporary directory. Three loops
run over the same lines, in memory, interleaved (best of each):

* baseline: ``pyais.decode(*fragments)`` per message, the fragments grouped
  before timing (pyais checks no checksum and keeps no state);
* ``NmeaDecoder(decoder="pyais")`` per line (checksums, tag blocks,
  reassembly, duplicates, validation, per-minute counts, column buffers,
  pyais per message) and the frames built at ``take_positions()``/``take_statics()``;
* ``NmeaDecoder(decoder="fast")``: the same framing, the payloads bit-sliced
  in batches (:mod:`ingest.fastdecode`: compiled with numba when installed,
  else numpy), fed line by line (as the live worker feeds it) and in batches
  of 4096 lines with ``feed_lines`` (as ``decode_paths``, backfill and
  ``deci decode`` do: the checksums of a batch come from one prefix XOR, its
  simple lines and two-line messages are framed with array operations (the
  sentence checks compiled), their duplicates looked up a generation of the
  memo at a time, and their payloads sliced where they lie in the batch's bytes).

Printed: messages/s of each and the speed-ups against the bare loop (goal:
fast >= 5x), for a clean feed, one with 10 % duplicates and 1 % junk lines,
the real corpora, and ``decode_paths`` reading the file from disk with each
decoder. ``DECI_BENCH_QUICK=1`` makes a quarter of the file.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import pyais

from ingest.nmea import NmeaDecoder, decode_paths

MESSINA_BBOX = (15.45, 37.90, 15.80, 38.35)
START_MS = 1_700_000_000_000
REPEATS = 5


def simulated_lines(ships: int, duration_s: float, **dirt: float) -> list[str]:
    from ingest.simulate import simulate

    return [line for _, line in simulate(MESSINA_BBOX, ships=ships, seed=7, start_ms=START_MS,
                                         duration_s=duration_s, **dirt)]  # fmt: skip


def replicated_lines(n_min: int) -> list[str]:
    """Sentences of the real corpora, repeated with fresh leading epochs (one per line, 5 ms apart)."""
    from tests.conftest import SHARED_AIS

    sentences = []
    for name in (
        "simpleais/sample.ais",
        "dma_aislib/decode_encode_messages.txt",
        "pyais/tests/nmea_data_sample.txt",
    ):
        path = SHARED_AIS / name
        if path.is_file():
            for line in path.read_text().splitlines():
                if "!" in line:
                    sentences.append(line[line.index("!") :])
    if not sentences:
        raise SystemExit(f"bench_decode: no simulator and no corpora under {SHARED_AIS}")
    out = []
    t_ms = START_MS
    while len(out) < n_min:
        for s in sentences:
            out.append(f"{t_ms / 1000:.3f} {s}")
            t_ms += 5
    return out


def group_messages(lines: list[str]) -> list[tuple[str, ...]]:
    """The pyais baseline's input: the sentences of each complete message, leading epochs cut off."""
    groups: list[tuple[str, ...]] = []
    pending: dict[tuple[str, str], list[str]] = {}
    for line in lines:
        s = line.split(" ", 1)[-1]
        bang = s.find("!")
        if bang < 0:
            continue
        fields = s[bang:].split(",")
        if len(fields) < 7:
            continue
        if fields[1] == "1":
            groups.append((s,))
            continue
        key = (fields[4], fields[3])
        pending.setdefault(key, []).append(s)
        if fields[1] == fields[2]:
            groups.append(tuple(pending.pop(key)))
    return groups


def pyais_loop(groups: list[tuple[str, ...]]) -> tuple[float, int]:
    started = time.perf_counter()
    n = 0
    decode = pyais.decode
    for parts in groups:
        try:
            decode(*parts)
            n += 1
        except Exception:
            pass
    return time.perf_counter() - started, n


def ours_loop(lines: list[str], decoder: str = "fast", *, batched: bool = False, **kw: float) -> tuple[float, NmeaDecoder]:
    started = time.perf_counter()
    dec = NmeaDecoder(decoder=decoder, **kw)
    if batched:  # as decode_paths, backfill and deci decode feed it
        for k in range(0, len(lines), 4096):
            dec.feed_lines(lines[k : k + 4096])
    else:  # line by line, as the live worker
        feed = dec.feed
        for line in lines:
            feed(line)
    dec.finish()
    dec.take_positions()
    dec.take_statics()
    dec.take_minute_stats()
    return time.perf_counter() - started, dec


def compare(label: str, lines: list[str], **kw: float) -> float:
    groups = group_messages(lines)
    base_runs: list[float] = []
    runs: dict[str, list[tuple[float, NmeaDecoder]]] = {"pyais": [], "fast, by line": [], "fast": []}
    for _ in range(REPEATS):  # interleaved, best of each: a busy machine slows all alike
        base_runs.append(pyais_loop(groups)[0])
        for name, out in runs.items():
            out.append(ours_loop(lines, name.split(",")[0], batched=name == "fast", **kw))
    base_s = min(base_runs)
    best = {name: min(r[0] for r in out) for name, out in runs.items()}
    stats = runs["fast"][0][1].stats
    assert stats == runs["pyais"][0][1].stats, "the two decoders counted differently"
    print(f"   {label}: {len(lines):,} lines, {stats.messages:,} messages "
          f"({stats.positions:,} positions, {stats.statics:,} statics, {stats.duplicates:,} duplicates, "
          f"{sum(stats.rejected.values()):,} rejects)")  # fmt: skip
    print(f"      pyais.decode loop          : {len(groups) / base_s:12,.0f} messages/s  (1.00x)")
    for name in runs:
        print(f"      NmeaDecoder({name + ')':14s}: {stats.messages / best[name]:12,.0f} messages/s  "
              f"({base_s / best[name] * stats.messages / len(groups):.2f}x the bare loop; "
              f"{len(lines) / best[name]:,.0f} lines/s)")  # fmt: skip
    speedup = best["pyais"] / best["fast"]
    ratio = base_s / best["fast"] * stats.messages / len(groups)
    print(f"      fast / pyais path          : {speedup:.2f}x;  fast / bare pyais loop {ratio:.2f}x  (goal >= 5)")
    return ratio


def main(argv: list[str]) -> None:
    quick = os.environ.get("DECI_BENCH_QUICK", "") not in ("", "0")
    ships = 150 if quick else 600
    try:
        clean = simulated_lines(ships, 3600)
        dirty = simulated_lines(ships, 3600, duplicates=0.10, garbage=0.01)
        origin = f"ingest.simulate, {ships} ships, 1 h, Messina"
        clean_kw: dict[str, float] = {}
    except Exception as exc:  # the simulator belongs to another module: fall back to the corpora
        print(f"   (simulator unavailable: {exc!r}; using the real corpora)")
        clean = replicated_lines(50_000 if quick else 200_000)
        dirty = clean
        origin = "real corpora replicated with fresh times (0 s dedup window)"
        clean_kw = {"dedup_window_s": 0.0}
    from ingest import fastdecode

    kernel = "numpy" if fastdecode.compiled is None else "numba"
    print(f"   input: {origin}; the fast path's kernels: {kernel}")
    compare("clean feed", clean, **clean_kw)
    if dirty is not clean:
        compare("10% duplicates, 1% junk", dirty)
        try:  # real sentences, a unique leading epoch on every line (no tag block to reuse)
            # the corpora repeat their own duplicates (simpleais): a 0 s window decodes every message, like pyais
            lines = replicated_lines(50_000 if quick else 200_000)
            compare("real corpora, fresh epochs, no dedup", lines, dedup_window_s=0.0)
        except SystemExit as exc:
            print(f"   ({exc})")

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "feed.nmea"
        path.write_text("\n".join(clean) + "\n")
        size_mb = path.stat().st_size / 1e6
        for name in ("pyais", "fast"):
            started = time.perf_counter()
            result = decode_paths([path], records=False, decoder=name)
            took = time.perf_counter() - started
            print(f"   decode_paths from disk ({size_mb:.0f} MB), {name}: "
                  f"{result.stats.messages / took:,.0f} messages/s")  # fmt: skip


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
