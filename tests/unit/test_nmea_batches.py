"""NmeaDecoder.feed_lines: batches give what line-by-line feeding gives, the kept rejects in the same order.

The fast decoder frames the simple lines of a batch (single-fragment sentences behind a tag block time
or a leading epoch, and two-line messages) with array operations and feeds the others one by one; the
streams here mix both kinds where their state meets: ``$PGHP`` times, fragments pending across simple
lines until they expire, duplicates across a single sentence and a multipart one, two-part messages
taken whole or not, untimed lines, epochs in every spelling, checksums in both cases, and more than
one decode batch of messages.
"""

from __future__ import annotations

import random

import numpy as np
import pandas as pd
import pytest

from ingest import fastdecode
from ingest.nmea import NmeaDecoder, _simple_lines, record_to_json
from ingest.records import RejectCounter
from ingest.simulate import simulate

T0_MS = 1_700_000_000_000
MESSINA = (15.45, 37.90, 15.80, 38.35)


def xor(text: str) -> int:
    value = 0
    for ch in text.encode("ascii"):
        value ^= ch
    return value


def sentence(body: str, *, lower: bool = False) -> str:
    hh = f"{xor(body):02x}" if lower else f"{xor(body):02X}"
    return f"!{body}*{hh}"


def tag(time_s: float) -> str:
    inside = f"s:test,c:{time_s:g}"
    return f"\\{inside}*{xor(inside):02X}\\"


def sim_lines(seconds: float, **dirt: float) -> list[str]:
    return [line for _, line in simulate(MESSINA, ships=40, seed=3, start_ms=T0_MS, duration_s=seconds, **dirt)]


def mixed_stream(seed: int) -> list[str]:
    """Simulated lines with the hard cases put in between, at random places."""
    rng = random.Random(seed)
    base = sim_lines(2400, duplicates=0.1, garbage=0.02)
    single = "AIVDM,1,1,,A,13cqD7@000Q78PtEgojWSP0iP000,0"
    frag1 = "AIVDM,2,1,7,B,53MOS?h2E:gQE7S0T@05@h4q@T>1=0U8UB3D00179hB666pbh?TSm51DQ0C@,0"
    frag2 = "AIVDM,2,2,7,B,00000000000,2"
    out: list[str] = []
    t_s = T0_MS / 1000
    for line in base:
        out.append(line)
        if rng.random() > 0.08:
            continue
        t_s += rng.random() * 3
        kind = rng.randrange(15)
        if kind == 0:  # a $PGHP time, then a simple line (which uses its own time), then an untimed sentence
            body = "PGHP,1,2023,11,14,22,13,25,123,,,,"
            out += [f"${body}*{xor(body):02X}", f"{t_s:.3f} {sentence(single)}", sentence(single)]
        elif kind == 1:  # a $PGHP time used by the next untimed sentence
            body = "PGHP,1,2023,11,14,22,13,26,5,,,,"
            out += [f"${body}*{xor(body):02X}", sentence(single)]
        elif kind == 2:  # a first fragment left pending, then simple lines far later
            out += [tag(t_s) + sentence(frag1)]
            t_s += 30
        elif kind == 3:  # the same message single and in two fragments: duplicates across both forms
            whole = "AIVDM,1,1,,B,53MOS?h2E:gQE7S0T@05@h4q@T>1=0U8UB3D00179hB666pbh?TSm51DQ0C@00000000000,2"
            out += [tag(t_s) + sentence(whole), tag(t_s) + sentence(frag1), tag(t_s) + sentence(frag2)]
        elif kind == 4:  # epochs in other spellings: ms, trailing point, tab, two points, 16+ digits, negative
            out += [f"{int(t_s * 1000)} {sentence(single)}", f"{int(t_s)}. {sentence(single)}",
                    f"{t_s:.3f}\t{sentence(single)}", f"{t_s:.3f}.1 {sentence(single)}",
                    f"000000{t_s:.6f} {sentence(single)}", f"{t_s:.2f}  {sentence(single)}"]  # fmt: skip
        elif kind == 5:  # checksums in lower case, mixed case, wrong
            good = sentence(single, lower=True)
            mixed = good[:-2] + good[-2].upper() + good[-1] if good[-2].isalpha() and good[-1].isalpha() else good
            out += [tag(t_s) + good, tag(t_s) + mixed, tag(t_s) + good[:-1] + "0"]
        elif kind == 6:  # blanks, a leading blank, trailing text after the checksum
            out += ["", "   ", " " + tag(t_s) + sentence(single), tag(t_s) + sentence(single) + ",s1234,d-100,T1.2,1700000000"]
        elif kind == 7:  # tag blocks: no time, bad checksum, no sentence after, two of them
            inside = "s:x"
            out += [f"\\{inside}*{xor(inside):02X}\\" + sentence(single), "\\c:1700000000*00\\" + sentence(single),
                    tag(t_s), tag(t_s) + tag(t_s) + sentence(single)]  # fmt: skip
        elif kind == 8:  # fields: talkers, fill, empty payload, too many fields, fragments 1 of 1 spelled oddly
            out += [tag(t_s) + sentence(single.replace("AIVDM", "BSVDO")), tag(t_s) + sentence(single[:-1] + "6"),
                    tag(t_s) + sentence("AIVDM,1,1,,A,,0"), tag(t_s) + sentence(single + ",9"),
                    tag(t_s) + sentence(single.replace("1,1,", "01,1,")), tag(t_s) + sentence(single.replace("AIVDM", "AIVDMX"))]  # fmt: skip
        elif kind == 9:  # time going back beyond the duplicate window
            out += [f"{t_s - 40:.3f} {sentence(single)}", f"{t_s:.3f} {sentence(single)}"]
        elif kind == 10:  # not ASCII inside a batch, and a line with a newline in it
            out += [tag(t_s) + sentence(single) + " é", f"{t_s:.3f} {sentence(single)}\n{sentence(single)}"]
        elif kind == 11:  # an untimed first fragment (no time to expire it), then timed lines
            out += [sentence(frag1)]
        elif kind == 12:  # a payload that pyais cannot decode, a short one, a type the index does not use
            out += [tag(t_s) + sentence("AIVDM,1,1,,A,w,0"), tag(t_s) + sentence("AIVDM,1,1,,A,1,0"),
                    tag(t_s) + sentence("AIVDM,1,1,,A,D02;ePQ1F@N?nP00000,2")]  # fmt: skip
        elif kind == 13:  # two-part messages: repeated, parts far apart, of two channels, an untimed second part
            other = frag2.replace(",B,", ",A,")
            out += [tag(t_s) + sentence(frag1), tag(t_s) + sentence(frag2),
                    tag(t_s + 1) + sentence(frag1), tag(t_s + 1) + sentence(frag2),
                    tag(t_s + 2) + sentence(frag1), tag(t_s + 14) + sentence(frag2),
                    tag(t_s + 15) + sentence(frag1), tag(t_s + 15) + sentence(other),
                    tag(t_s + 16) + sentence(frag1), sentence(frag2)]  # fmt: skip
            t_s += 16
        else:  # a far-future epoch and a zero one
            out += [f"99999999999999 {sentence(single)}", f"0 {sentence(single)}"]
    return out


def run(lines: list[str], decoder: str, batch: int | None, path, records: bool = True, **kw) -> dict:
    rejects = RejectCounter(path)
    d = NmeaDecoder(decoder=decoder, records=records, rejects=rejects, source="t", **kw)
    receive = [T0_MS + 7 * i if i % 3 else None for i in range(len(lines))]
    if batch is None:
        for line, rt in zip(lines, receive, strict=True):
            d.feed(line, rt)
    else:
        for k in range(0, len(lines), batch):
            d.feed_lines(lines[k : k + batch], receive[k : k + batch])
    d.finish()
    out = {
        "records": [record_to_json(r) for r in d.take_records()] if records else [],
        "stats": d.stats.as_dict(),
        "positions": d.take_positions(),
        "statics": d.take_statics(),
        "minutes": d.take_minute_stats(),
        "rejects": dict(rejects.counts),
    }
    rejects.close()
    out["kept"] = path.read_text().splitlines()
    return out


def same(a: dict, b: dict, *, order: bool) -> None:
    assert a["stats"] == b["stats"]
    assert a["records"] == b["records"]
    for name in ("positions", "statics", "minutes"):
        pd.testing.assert_frame_equal(a[name], b[name], check_exact=True)
    assert a["rejects"] == b["rejects"]
    if order:
        assert a["kept"] == b["kept"]
    else:
        assert sorted(a["kept"]) == sorted(b["kept"])


@pytest.mark.parametrize("seed", [1, 2])
def test_batches_give_what_line_by_line_feeding_gives(tmp_path, seed) -> None:
    lines = mixed_stream(seed)
    assert len(lines) > 4096 * 2  # more than one decode batch
    by_line = run(lines, "fast", None, tmp_path / "a.jsonl")
    assert by_line["stats"]["duplicates"] > 0 and by_line["stats"]["time_lines"] > 0
    assert {"orphan_fragment", "bad_checksum", "not_ais", "malformed_sentence"} <= set(by_line["rejects"])
    for size in (4096, 1000, 37):
        same(run(lines, "fast", size, tmp_path / f"b{size}.jsonl"), by_line, order=True)
    same(run(lines, "pyais", None, tmp_path / "c.jsonl"), by_line, order=False)


def test_short_windows_and_expiry(tmp_path) -> None:
    lines = mixed_stream(3)
    kw = {"dedup_window_s": 0.0, "fragment_expiry_s": 0.5}
    by_line = run(lines, "fast", None, tmp_path / "a.jsonl", **kw)
    same(run(lines, "fast", 4096, tmp_path / "b.jsonl", **kw), by_line, order=True)
    same(run(lines, "pyais", 500, tmp_path / "c.jsonl", **kw), by_line, order=False)


def test_without_records_the_batches_give_the_frames_of_the_pyais_path(tmp_path) -> None:
    # without records the fast path keeps the common statics (types 5 and 19) as columns
    lines = mixed_stream(4)
    reference = run(lines, "pyais", None, tmp_path / "a.jsonl", records=False)
    assert reference["records"] == [] and len(reference["statics"]) > 100
    assert set(reference["statics"]["msg_type"]) >= {5, 24}
    by_line = run(lines, "fast", None, tmp_path / "b.jsonl", records=False)
    same(by_line, reference, order=False)
    for size in (4096, 37):
        same(run(lines, "fast", size, tmp_path / f"c{size}.jsonl", records=False), by_line, order=True)


@pytest.mark.skipif(fastdecode.compiled is None, reason="numba is not installed: the numpy framing is the only one")
def test_the_compiled_framing_finds_what_the_numpy_framing_finds() -> None:
    lines = mixed_stream(5) + [line[: len(line) // 2] for line in mixed_stream(6)[:3000]]
    lines = [line for line in lines if line.isascii() and "\n" not in line]
    simple = pairs = 0
    for k in range(0, len(lines), 1500):
        text = "\n".join(lines[k : k + 1500])
        buf = np.frombuffer(text.encode("ascii"), dtype=np.uint8)
        lengths = np.array([len(line) for line in lines[k : k + 1500]], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths[:-1] + 1)]).astype(np.int64)
        args = (text, buf, np.bitwise_xor.accumulate(buf), starts, starts + lengths)
        compiled, reference = _simple_lines(*args, compiled=True), _simple_lines(*args, compiled=False)
        for name in ("simple", "time_ms", "pay_start", "pay_len", "fill", "pair"):
            np.testing.assert_array_equal(getattr(compiled, name), getattr(reference, name), err_msg=name)
        simple += int(reference.simple.sum())
        pairs += int(reference.pair.sum()) if reference.pair is not None else 0
    assert simple > 5_000 and pairs > 100
