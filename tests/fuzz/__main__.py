"""The long fuzz run: ``python -m tests.fuzz --count 1000000`` (``make fuzz``).

Generates ``--count`` malformed inputs in total, shared among the targets of
:mod:`tests.fuzz.targets` by ``--share``, each made by the same generators as
the hypothesis tests but from ``random.Random(seed, index)`` (so input ``i``
of seed ``s`` can be made again), and checks every one with
:mod:`tests.fuzz.invariants` (the decoder's frame checks on every
``--full-every``-th stream, the count checks on all). Warnings are errors, as
in the test suite.

Prints counts per target and per reason and the throughput; on the first
failure (an exception other than the documented ones, or a broken invariant)
writes the input to ``--crash-dir`` as a replayable JSON file and exits 1.
``--atheris-runs N`` also runs the coverage-guided atheris harness of
:mod:`tests.fuzz.atheris_fuzz` for ``N`` executions per target.
"""

from __future__ import annotations

import argparse
import multiprocessing
import random
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from tests.fuzz import invariants
from tests.fuzz.draw import RandomDraw
from tests.fuzz.targets import TARGETS, Context, dump_case

DEFAULT_SHARES = "nmea=770,nmea_paths=200,nmea_file=15,csv=10,parquet=5"


def parse_shares(text: str) -> dict[str, int]:
    shares: dict[str, int] = {}
    for item in text.split(","):
        name, _, weight = item.partition("=")
        name = name.strip()
        if name not in TARGETS:
            raise SystemExit(f"--share: unknown target {name!r}; targets are {', '.join(TARGETS)}")
        try:
            shares[name] = int(weight)
        except ValueError:
            raise SystemExit(f"--share: {item!r} is not target=WEIGHT (a whole number)") from None
    if not shares or sum(shares.values()) <= 0 or min(shares.values()) < 0:
        raise SystemExit("--share: give at least one target a positive weight")
    return shares


def schedule(shares: dict[str, int]) -> list[str]:
    """One cycle of target names, each as often as its weight, spread out (not in runs)."""
    total = sum(shares.values())
    slots: list[tuple[float, str]] = []
    for name, w in shares.items():
        slots += [((k + 0.5) / w, name) for k in range(w)]
    cycle = [name for _, name in sorted(slots)]
    assert len(cycle) == total
    return cycle


def case_rng(seed: int, index: int) -> random.Random:
    return random.Random(seed * 1_000_003 + index)


def write_crash(crash_dir: Path, target: str, case, seed: int, index: int, exc: BaseException) -> Path:
    crash_dir.mkdir(parents=True, exist_ok=True)
    path = crash_dir / f"{target}-seed{seed}-{index}.json"
    tb = "".join(traceback.format_exception(exc))
    path.write_text(dump_case(target, case, note=f"seed {seed} input {index}\n{tb}"), encoding="utf-8")
    return path


def failure_key(exc: BaseException) -> str:
    """Exception type and the innermost project frame: failures with the same key are one bug."""
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "/ingest/" in f.filename.replace("\\", "/")] or frames
    where = f"{Path(ours[-1].filename).name}:{ours[-1].lineno}" if ours else "?"
    text = str(exc).split(":")[0][:60] if isinstance(exc, invariants.InvariantError) else ""
    return f"{type(exc).__name__} at {where} {text}".strip()


@dataclass
class Tally:
    """What one worker of the run counted."""

    per_target: Counter[str] = field(default_factory=Counter)
    seconds: Counter[str] = field(default_factory=Counter)
    reasons: dict[str, Counter[str]] = field(default_factory=dict)
    failures: Counter[str] = field(default_factory=Counter)
    lines_fed: int = 0
    stopped: bool = False

    def add(self, other: Tally) -> None:
        self.per_target.update(other.per_target)
        self.seconds.update(other.seconds)
        for name, c in other.reasons.items():
            self.reasons.setdefault(name, Counter()).update(c)
        self.failures.update(other.failures)
        self.lines_fed += other.lines_fed
        self.stopped |= other.stopped


def work_share(count: int, seed: int, shares: dict[str, int], crash_dir: Path, full_every: int, work: Path,
               keep_going: bool, job: int = 0, jobs: int = 1, stop=None) -> Tally:
    """Inputs ``job, job + jobs, ...`` below ``count`` (one worker's share of the run)."""
    cycle = schedule(shares)
    tally = Tally(reasons={name: Counter() for name in shares})
    work = work / f"job{job}"
    taps = {name: invariants.RejectsTap(work / f"rejects-{name}") for name in shares}
    start = last = time.perf_counter()
    try:
        for i in range(job, count, jobs):
            if stop is not None and (i // jobs) % 256 == 0 and stop.is_set():
                tally.stopped = True
                break
            name = cycle[i % len(cycle)]
            target = TARGETS[name]
            t0 = time.perf_counter()
            case = target.make(RandomDraw(case_rng(seed, i)))
            ctx = Context(work / "input", taps[name], full=(tally.per_target[name] % full_every == 0))
            try:
                got = target.run(case, ctx)
            except Exception as exc:  # every failure is reported with its input
                key = failure_key(exc)
                tally.failures[key] += 1
                if tally.failures[key] == 1:
                    path = write_crash(crash_dir, name, case, seed, i, exc)
                    print(f"FAIL {name} input {i} (seed {seed}): {type(exc).__name__}: {str(exc)[:300]}\n"
                          f"input written to {path}; replay with python -m tests.fuzz --replay {path}", flush=True)
                if not keep_going:
                    if stop is not None:
                        stop.set()
                    tally.stopped = True
                    break
                taps[name].take()  # whatever the failed input left in the rejects file
                continue
            tally.seconds[name] += time.perf_counter() - t0
            tally.per_target[name] += 1
            tally.reasons[name].update(got)
            if name == "nmea":
                tally.lines_fed += len(case.lines)
            now = time.perf_counter()
            if now - last >= 60:
                last = now
                done = sum(tally.per_target.values())
                print(f"... job {job}: {done:,} inputs, {done / (now - start):,.0f}/s", flush=True)
    finally:
        for tap in taps.values():
            tap.close()
    return tally


def _job(args: tuple) -> Tally:
    warnings.simplefilter("error")
    return work_share(*args)


def run(count: int, seed: int, shares: dict[str, int], crash_dir: Path, full_every: int, work: Path,
        out=None, keep_going: bool = False, jobs: int = 1) -> int:
    """The whole run (``jobs`` processes share the inputs); prints the summary; 0 when nothing failed."""
    out = out or sys.stdout
    start = time.perf_counter()
    if jobs == 1:
        tally = work_share(count, seed, shares, crash_dir, full_every, work, keep_going)
    else:
        ctx = multiprocessing.get_context("fork")
        stop = ctx.Manager().Event()
        with ctx.Pool(jobs) as pool:
            parts = pool.map(_job, [(count, seed, shares, crash_dir, full_every, work, keep_going, k, jobs, stop)
                                    for k in range(jobs)])
        tally = Tally(reasons={name: Counter() for name in shares})
        for part in parts:
            tally.add(part)
    elapsed = max(time.perf_counter() - start, 1e-9)
    done = sum(tally.per_target.values())
    verdict = f"{sum(tally.failures.values()):,} failures" if tally.failures else "no failure"
    print(f"fuzz: {done:,} inputs checked in {elapsed:,.1f} s ({done / elapsed:,.0f} inputs/s, {jobs} job(s)), "
          f"seed {seed}, {verdict}", file=out)
    for key, k in tally.failures.most_common():
        print(f"  FAIL x{k:,}: {key}", file=out)
    for name in shares:
        n = tally.per_target[name]
        rate = n / tally.seconds[name] if tally.seconds[name] else 0.0
        extra = f", {tally.lines_fed:,} lines fed" if name == "nmea" else ""
        print(f"  {name}: {n:,} inputs{extra}, {rate:,.0f}/s per job", file=out)
        for reason, k in sorted(tally.reasons[name].items(), key=lambda kv: -kv[1]):
            print(f"    {reason}: {k:,}", file=out)
    out.flush()
    return 1 if tally.failures or tally.stopped else 0


def replay_file(path: Path, work: Path, out=None) -> int:
    out = out or sys.stdout
    from tests.fuzz.targets import replay

    try:
        got = replay(path, work)
    except Exception:
        traceback.print_exc(file=out)
        return 1
    print(f"{path}: passes ({dict(got)})", file=out)
    return 0


def run_atheris(runs: int, crash_dir: Path, out=None) -> int:
    out = out or sys.stdout
    crash_dir.mkdir(parents=True, exist_ok=True)
    status = 0
    for name in ("nmea", "csv"):
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "tests.fuzz.atheris_fuzz", name, f"-runs={runs}",
               f"-artifact_prefix={crash_dir}/atheris-{name}-", "-print_final_stats=1"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        stats = [ln for ln in proc.stderr.splitlines() if ln.startswith(("stat::number_of_executed_units",
                                                                         "stat::peak_rss_mb", "Done "))]
        print(f"atheris {name}: exit {proc.returncode} in {time.perf_counter() - t0:,.1f} s; "
              + "; ".join(stats), file=out)
        if proc.returncode != 0:
            print(proc.stderr[-4000:], file=out)
            status = 1
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=1_000_000, help="inputs in total (default 1,000,000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the run (default 0)")
    parser.add_argument("--share", default=DEFAULT_SHARES, help=f"target=weight,... (default {DEFAULT_SHARES})")
    parser.add_argument("--crash-dir", type=Path, default=Path("var/fuzz/crashes"),
                        help="where a failing input is written (default var/fuzz/crashes)")
    parser.add_argument("--full-every", type=int, default=16,
                        help="full decoder checks (frames, records, minutes) on every N-th stream (default 16)")
    parser.add_argument("--atheris-runs", type=int, default=0,
                        help="also run the atheris harness this many executions per target (default 0: off)")
    parser.add_argument("--jobs", type=int, default=1, help="processes sharing the inputs (default 1)")
    parser.add_argument("--keep-going", action="store_true",
                        help="do not stop at the first failure: write the first input of each distinct failure")
    parser.add_argument("--replay", type=Path, help="replay one crash or regression file and exit")
    args = parser.parse_args(argv)
    warnings.simplefilter("error")
    with tempfile.TemporaryDirectory(prefix="deci-fuzz-") as tmp:
        work = Path(tmp)
        if args.replay:
            return replay_file(args.replay, work)
        if args.count < 0 or args.full_every < 1:
            raise SystemExit("--count must be >= 0 and --full-every >= 1")
        status = run(args.count, args.seed, parse_shares(args.share), args.crash_dir, args.full_every, work,
                     keep_going=args.keep_going, jobs=max(1, args.jobs))
    if status == 0 and args.atheris_runs > 0:
        status = run_atheris(args.atheris_runs, args.crash_dir)
    return status


if __name__ == "__main__":
    sys.exit(main())
