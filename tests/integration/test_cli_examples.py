"""Every example command of the ``--help`` texts and of the README's ``sh`` blocks, run as written.

Each example runs as a real process in its own temporary folder (the default config, so SQLite and
Parquet go to that folder's ``var/``; ``config/`` links to the project's), with what it needs in front
of it (a simulated log for ``deci decode var/sim.nmea``, a MarineCadastre export for the backfill
examples, last month's minutes for the report, a feed for ``deci ingest --source tcp://...``, a Dask
scheduler and worker for ``--scheduler``). Commands that run until stopped (serve, ingest, a TCP
feed) are started, checked once they are up, and stopped with Ctrl-C (SIGINT). Everything is on
loopback: the fixed ports of the examples (8000, 10110, 5631, 8786) and the address 10.0.0.5 are
replaced by free loopback ports, as other programs on the machine may hold those. ``.venv/bin/deci``
and ``deci`` are this project's ``python -m service``.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
import os
import re
import shlex
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from service.cli import build_parser
from tests.api_helpers import wait_healthy

PROJECT_ROOT = Path(__file__).resolve().parents[2]
README = PROJECT_ROOT / "README.md"
DECI = [sys.executable, "-m", "service"]
EXAMPLE_PORTS = ("8000", "10110", "5631", "8786")


# ----------------------------------------------------------------------------- where the examples are


def help_examples() -> list[str]:
    """The lines of every ``examples:`` block of ``deci --help`` and each ``deci COMMAND --help``."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    out: list[str] = []
    for p in [parser, *sub.choices.values()]:
        block = False
        for line in p.format_help().splitlines():
            if line.strip() == "examples:":
                block = True
            elif block and not line.strip():
                block = False
            elif block:
                out.append(line.split("  #")[0].strip())
    return out


def readme_examples() -> list[str]:
    """Lines of the README's ``sh`` code blocks that run deci (comments after ``#`` left out)."""
    text = README.read_text(encoding="utf-8")
    out: list[str] = []
    for block in re.findall(r"^```sh\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.splitlines():
            command = re.sub(r"\s+#.*$", "", line).strip()
            if re.match(r"(\.venv/bin/)?deci\s", command):
                out.append(command.removeprefix(".venv/bin/"))
    return out


# ----------------------------------------------------------------------------- what each needs


@dataclass
class Example:
    prepare: list[str] = field(default_factory=list)   # names of PREPARE steps, in order
    up: str | None = None                               # long-running: "healthz" or a text in its output
    check: Callable[[Path, subprocess.CompletedProcess[str]], None] | None = None
    slow: bool = False                                  # only with --run-slow (tests/integration/test_backfill_dask.py
                                                        # runs Dask in the default suite)


def _stored_minutes(folder: Path, area: str = "messina") -> int:
    with sqlite3.connect(folder / "var" / "deci.sqlite") as con:
        return int(con.execute("SELECT COUNT(*) FROM minutes WHERE area = ?", (area,)).fetchone()[0])


def _point_cloud(folder: Path, done: subprocess.CompletedProcess[str]) -> None:
    rows = list(csv.DictReader(io.StringIO(done.stdout)))
    assert [r["radius"] for r in rows] == ["10.0", "20.0", "30.0", "40.0", "50.0", "60.0", "70.0", "inf"]
    assert all(int(r["n"]) == 100 for r in rows)  # the example cloud's 100 points


def _nmea_file(name: str, minutes: int) -> Callable[[Path, subprocess.CompletedProcess[str]], None]:
    def check(folder: Path, done: subprocess.CompletedProcess[str]) -> None:
        path = folder / name
        opener = gzip.open if name.endswith(".gz") else open
        with opener(path, "rt", encoding="ascii") as fh:
            times = [int(m.group(1)) for line in fh if (m := re.search(r"c:(\d+)", line))]
        assert times and 60 * (minutes - 1) <= max(times) - min(times) <= 60 * minutes
    return check


def _decoded_head(folder: Path, done: subprocess.CompletedProcess[str]) -> None:
    lines = done.stdout.splitlines()
    assert len(lines) == 10 and all(json.loads(x)["kind"] in ("position", "static") for x in lines)
    stats = json.loads(done.stderr[done.stderr.index("{"):])
    assert stats["positions"] > 10  # counted to the end of the file, not only the 10 lines shown


def _backfilled(folder: Path, done: subprocess.CompletedProcess[str]) -> None:
    assert "backfill: 1 file(s)" in done.stderr, done.stderr
    # The export spans 00:00 to 00:10 UTC: minutes 00:00 ... 00:09.
    assert _stored_minutes(folder) == 10


def _report_written(folder: Path, done: subprocess.CompletedProcess[str]) -> None:
    label = previous_month_label()
    summary = json.loads((folder / "reports" / "messina" / label / "report.json").read_text(encoding="utf-8"))
    assert summary["total"]["minutes"] == _stored_minutes(folder) > 0
    assert (folder / "reports" / "messina" / label / "report.html").is_file()


def write_scans(folder: Path) -> None:
    """model.ply and scan.ply: a sampled sphere of radius 20 (mm) and the same sphere 0.3 larger."""
    rng = np.random.default_rng(5)
    v = rng.normal(size=(4000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for name, radius in (("model.ply", 20.0), ("scan.ply", 20.3)):
        pts = v * radius
        header = ("ply\nformat ascii 1.0\n"
                  f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
        (folder / name).write_text(header + "".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in pts),
                                   encoding="ascii")


def _deda_written(folder: Path, done: subprocess.CompletedProcess[str]) -> None:
    rows = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r["radius"] for r in rows] == [1.5, 2, 2.5, 3, 3.5]
    assert all(r["n_model"] == r["n_test"] == 4000 and r["Q"] != 0 for r in rows)
    assert all((folder / f"q_r{r}.ply").is_file() and (folder / f"q_r{r}.png").is_file()
               for r in ("1.5", "2", "2.5", "3", "3.5"))


EXAMPLES: dict[str, Example] = {
    # README
    "deci point-cloud config/examples/cloud_100.csv --radius 10,20,30,40,50,60,70,inf": Example(check=_point_cloud),
    "deci simulate --minutes 30 --speed 0 --out var/sim.nmea": Example(check=_nmea_file("var/sim.nmea", 30)),
    "deci decode var/sim.nmea --stats - | head": Example(prepare=["var/sim.nmea"], check=_decoded_head),
    "deci backfill 'exports/AIS_2018_*.csv.gz' --area messina": Example(prepare=["exports"], check=_backfilled),
    "deci ingest --source tcp://127.0.0.1:10110": Example(prepare=["feed:10110"], up=": connected"),
    "deci serve --port 8000": Example(up="healthz"),
    "deci serve --port 8000 --workers 2": Example(up="healthz"),
    "deci report --area messina --month previous --out 'reports/{area}/{period}'": Example(
        prepare=["previous month"], check=_report_written),
    "deci backfill 'exports/AIS_2018_*.csv.gz' --workers 2": Example(prepare=["exports"], check=_backfilled,
                                                                     slow=True),
    "deci backfill 'exports/AIS_2018_*.csv.gz' --scheduler tcp://10.0.0.5:8786 --connect-timeout 30": Example(
        prepare=["exports", "scheduler:8786"], check=_backfilled, slow=True),
    "deci deda model.ply scan.ply --radius 1.5,2,2.5,3,3.5 --per-point q.ply --png q.png": Example(
        prepare=["scans"], check=_deda_written),
    # deci simulate --help
    "deci simulate --minutes 60 --speed 0 --out var/messina-hour.nmea": Example(
        check=_nmea_file("var/messina-hour.nmea", 60)),
    "deci simulate --area solent --start 2024-05-01T00:00 --end 2024-05-01T02:00 --speed 0 --out solent.nmea.gz":
        Example(check=_nmea_file("solent.nmea.gz", 120)),
    "deci simulate --tcp-listen 127.0.0.1:5631 --speed 1": Example(up="listening on tcp://127.0.0.1:"),
    "deci ingest --source tcp://127.0.0.1:5631": Example(prepare=["feed:5631"], up=": connected"),
}


def test_every_example_has_a_run_below() -> None:
    found = help_examples() + readme_examples()
    assert len(found) >= 13
    assert set(found) == set(EXAMPLES), "an example was added or changed: say here how it is run"


# ----------------------------------------------------------------------------- inputs


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def env() -> dict[str, str]:
    out = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT), "MPLBACKEND": "Agg"}
    for key in list(out):
        if key.startswith("DECI_"):
            out.pop(key)
    return out


def run(argv: list[str], cwd: Path, timeout_s: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=cwd, env=env(), capture_output=True, text=True, timeout=timeout_s, check=False)


def previous_month_label() -> str:
    local = datetime.now(UTC).astimezone(ZoneInfo("Europe/Rome"))
    first = local.replace(day=1)
    last = first - timedelta(days=1)
    return f"{last.year:04d}-{last.month:02d}"


def write_export(folder: Path) -> None:
    """A MarineCadastre CSV export in the Strait of Messina: 6 ships every 10 s, 00:00 to 00:10 UTC."""
    header = ("MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,Length,"
              "Width,Draft,Cargo,TransceiverClass")
    rows = [header]
    start = datetime(2018, 1, 1, tzinfo=UTC)
    for t in range(0, 600, 10):
        for ship in range(6):
            lat = 38.0 + 0.03 * ship
            lon = 15.5 + 5.87e-5 * t  # 10 knots eastward at 38 N
            stamp = (start + timedelta(seconds=t)).strftime("%Y-%m-%dT%H:%M:%S")
            rows.append(f"{367000100 + ship},{stamp},{lat:.6f},{lon:.6f},10.0,90.0,90,SHIP{ship},,,70,0,"
                        f"{100 + 10 * ship},20,5,70,A")
    (folder / "exports").mkdir()
    with gzip.open(folder / "exports" / "AIS_2018_01_01.csv.gz", "wt", encoding="utf-8") as fh:
        fh.write("\n".join(rows) + "\n")


def write_previous_month(folder: Path) -> None:
    tz = ZoneInfo("Europe/Rome")
    y, m = map(int, previous_month_label().split("-"))
    start = datetime(y, m, 10, 12, 0, tzinfo=tz).astimezone(UTC)
    done = run([*DECI, "simulate", "--start", start.isoformat(), "--minutes", "12", "--speed", "0",
                "--ships", "10", "--out", "last-month.nmea", "-q"], folder)
    assert done.returncode == 0, done.stderr
    done = run([*DECI, "backfill", "last-month.nmea", "--no-progress"], folder)
    assert done.returncode == 0, done.stderr


class Background:
    """Processes started for an example (a feed, a scheduler), stopped at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, argv: list[str], cwd: Path, log: Path) -> subprocess.Popen[bytes]:
        with log.open("wb") as fh:
            proc = subprocess.Popen(argv, cwd=cwd, env=env(), stdout=fh, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def wait_for_text(path: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in path.read_text(errors="replace"):
        assert proc.poll() is None, path.read_text(errors="replace")[-3000:]
        assert time.monotonic() < deadline, f"no {text!r} within {timeout_s:g} s: " + path.read_text()[-3000:]
        time.sleep(0.1)


def prepare(step: str, folder: Path, ports: dict[str, int], background: Background) -> None:
    if step == "var/sim.nmea":
        (folder / "var").mkdir(exist_ok=True)
        done = run([*DECI, "simulate", "--minutes", "5", "--speed", "0", "--out", "var/sim.nmea", "-q"], folder)
        assert done.returncode == 0, done.stderr
    elif step == "exports":
        write_export(folder)
    elif step == "previous month":
        write_previous_month(folder)
    elif step == "scans":
        write_scans(folder)
    elif step.startswith("feed:"):
        port = ports[step.split(":")[1]]
        log = folder / "feed.log"
        proc = background.start([*DECI, "simulate", "--tcp-listen", f"127.0.0.1:{port}", "--speed", "60"],
                                folder, log)
        wait_for_text(log, "listening on", proc)
    elif step.startswith("scheduler:"):
        dask = Path(sys.executable).with_name("dask")
        if not dask.exists():
            pytest.skip(f"the dask command is not installed beside {sys.executable} (pip install 'deci[dask]')")
        address = f"tcp://127.0.0.1:{ports[step.split(':')[1]]}"
        log = folder / "scheduler.log"
        proc = background.start([str(dask), "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":")[-1],
                                 "--no-dashboard"], folder, log)
        wait_for_text(log, "Scheduler at", proc)
        worker_log = folder / "worker.log"
        worker = background.start([str(dask), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                   "--no-dashboard"], folder, worker_log)
        wait_for_text(log, "Register worker", worker)
    else:
        raise AssertionError(f"no preparation {step!r}")


def localise(example: str, ports: dict[str, int]) -> str:
    """The example with its fixed ports (and the address 10.0.0.5) replaced by free loopback ones."""
    text = example.replace("10.0.0.5", "127.0.0.1")
    for fixed, port in ports.items():
        text = re.sub(rf"(?<=[: ]){fixed}\b", str(port), text)
    return text


@pytest.mark.parametrize(
    "example",
    [pytest.param(e, marks=[pytest.mark.slow] if spec.slow else []) for e, spec in EXAMPLES.items()],
    ids=[e[:60] for e in EXAMPLES],
)
def test_the_example_runs(example: str, tmp_path: Path) -> None:
    spec = EXAMPLES[example]
    (tmp_path / "config").symlink_to(PROJECT_ROOT / "config", target_is_directory=True)
    ports = {fixed: free_port() for fixed in EXAMPLE_PORTS}
    background = Background()
    try:
        for step in spec.prepare:
            prepare(step, tmp_path, ports, background)
        command = localise(example, ports)
        deci = shlex.join(DECI)
        shell = "set -o pipefail; " + re.sub(r"^deci\b", lambda _: deci, command)
        if spec.up is None:
            done = subprocess.run(["bash", "-c", shell], cwd=tmp_path, env=env(), capture_output=True, text=True,
                                  timeout=300, check=False)
            assert done.returncode == 0, done.stderr[-3000:]
            assert "Traceback" not in done.stderr
            assert spec.check is not None
            spec.check(tmp_path, done)
            return
        log = tmp_path / "example.log"
        proc = background.start(["bash", "-c", "exec " + shell.removeprefix("set -o pipefail; ")], tmp_path, log)
        if spec.up == "healthz":
            port = int(re.search(r"--port (\d+)", command).group(1))  # type: ignore[union-attr]
            wait_healthy(f"http://127.0.0.1:{port}", proc, timeout_s=60, output=lambda: log.read_text()[-3000:])
        else:
            wait_for_text(log, spec.up, proc)
        if example.startswith("deci simulate --tcp-listen"):  # a client gets NMEA lines with tag-block times
            port = int(command.split(":")[1].split()[0])
            with socket.create_connection(("127.0.0.1", port), timeout=10) as conn:
                first = conn.makefile("rb").readline().decode("ascii")
            assert first.startswith("\\s:deci-sim,c:") and "!AIVDM" in first
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        output = log.read_text(errors="replace")
        assert code in (0, 130), output[-3000:]
        assert "Traceback" not in output, output[-3000:]
        if example.startswith("deci ingest"):  # its summary line: lines read from the feed
            summary = json.loads(next(ln for ln in output.splitlines() if ln.startswith('{"lines"')))
            assert summary["lines"] > 0 and not math.isnan(summary["lines"])
    finally:
        background.stop()
