"""Every option of every ``deci`` subcommand given a wrong value: exit status 2, one error line, no traceback.

The first case of each command runs as a real process (``python -m service``), the others through
the same ``service.cli.main`` in this process (the same parser, the same error handling, no
interpreter start), over a config in tmp_path (SQLite and Parquet there), on loopback, with a
time limit; the table below holds one wrong value for every option that takes one, and a test
checks that the table covers every such option of the parser.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from service.cli import build_parser
from tests import config_files

PROJECT_ROOT = Path(__file__).resolve().parents[2]
START_MS = 1_714_521_600_000  # 2024-05-01T00:00Z

# (subcommand, option, argv). Placeholders: {cfg} the config, {nmea} a minute of simulated NMEA,
# {csv} a 2-D point cloud, {file} an existing plain file, {tmp} the test's folder, {port} a free port.
CASES: list[tuple[str, str, list[str]]] = [
    ("run", "--config", ["run", "--config", "{tmp}/missing.toml", "--port", "{port}"]),
    ("run", "--source", ["run", "--config", "{cfg}", "--port", "{port}", "--source", "gopher://x:1"]),
    ("run", "--area", ["run", "--config", "{cfg}", "--port", "{port}", "--area", "atlantis"]),
    ("run", "--speed", ["run", "--config", "{cfg}", "--port", "{port}", "--speed", "-1"]),
    ("run", "--warmup", ["run", "--config", "{cfg}", "--port", "{port}", "--warmup", "-5"]),
    ("run", "--host", ["run", "--config", "{cfg}", "--port", "{port}", "--host", "256.1.1.1"]),
    ("run", "--port", ["run", "--config", "{cfg}", "--port", "70000"]),
    ("ingest", "--config", ["ingest", "--config", "{tmp}", "--source", "{nmea}"]),
    ("ingest", "--source", ["ingest", "--config", "{cfg}", "--source", "gopher://x:1"]),
    ("ingest", "--area", ["ingest", "--config", "{cfg}", "--source", "{nmea}", "--area", "atlantis"]),
    ("ingest", "--speed", ["ingest", "--config", "{cfg}", "--source", "replay:{nmea}", "--speed", "-1"]),
    ("ingest", "--status-every", ["ingest", "--config", "{cfg}", "--source", "{nmea}", "--status-every", "0"]),
    ("backfill", "--config", ["backfill", "--config", "{tmp}/missing.toml", "{nmea}"]),
    ("backfill", "inputs", ["backfill", "--config", "{cfg}", "{tmp}/missing.nmea"]),
    ("backfill", "--from", ["backfill", "--config", "{cfg}", "{nmea}", "--from", "yesterdy"]),
    ("backfill", "--to", ["backfill", "--config", "{cfg}", "{nmea}", "--to", "2024-13-01"]),
    ("backfill", "--area", ["backfill", "--config", "{cfg}", "{nmea}", "--area", "atlantis"]),
    ("backfill", "--summary", ["backfill", "--config", "{cfg}", "{nmea}", "--summary", "{file}/summary.json"]),
    ("backfill", "--scheduler", ["backfill", "--config", "{cfg}", "{nmea}", "--scheduler", "not a url"]),
    ("backfill", "--workers", ["backfill", "--config", "{cfg}", "{nmea}", "--workers", "0"]),
    ("backfill", "--connect-timeout", ["backfill", "--config", "{cfg}", "{nmea}", "--scheduler",
                                       "tcp://127.0.0.1:{port}", "--connect-timeout", "-1"]),
    ("serve", "--config", ["serve", "--config", "{file}", "--port", "{port}"]),
    ("serve", "--host", ["serve", "--config", "{cfg}", "--port", "{port}", "--host", "no.such.host.invalid"]),
    ("serve", "--port", ["serve", "--config", "{cfg}", "--port", "eighty"]),
    ("serve", "--workers", ["serve", "--config", "{cfg}", "--workers", "two"]),
    ("report", "--config", ["report", "--config", "{tmp}/missing.toml", "--area", "messina", "--month", "2024-05"]),
    ("report", "--area", ["report", "--config", "{cfg}", "--area", "atlantis", "--month", "2024-05"]),
    ("report", "--month", ["report", "--config", "{cfg}", "--area", "messina", "--month", "2024-13"]),
    ("report", "--year", ["report", "--config", "{cfg}", "--area", "messina", "--year", "24"]),
    ("report", "--out", ["report", "--config", "{cfg}", "--area", "messina", "--month", "2024-05", "--out", "{file}"]),
    ("report", "--api", ["report", "--config", "{cfg}", "--area", "messina", "--month", "2024-05",
                         "--api", "http://127.0.0.1:{port}"]),
    ("report", "--method", ["report", "--config", "{cfg}", "--area", "messina", "--month", "2024-05",
                            "--method", "numpy"]),
    ("simulate", "--config", ["simulate", "--config", "{tmp}/missing.toml", "--minutes", "1"]),
    ("simulate", "--area", ["simulate", "--config", "{cfg}", "--minutes", "1", "--area", "atlantis"]),
    ("simulate", "--ships", ["simulate", "--config", "{cfg}", "--minutes", "1", "--ships", "-3"]),
    ("simulate", "--seed", ["simulate", "--config", "{cfg}", "--minutes", "1", "--seed", "abc"]),
    ("simulate", "--minutes", ["simulate", "--config", "{cfg}", "--minutes", "-1"]),
    ("simulate", "--end", ["simulate", "--config", "{cfg}", "--start", "2024-05-01", "--end", "soon"]),
    ("simulate", "--start", ["simulate", "--config", "{cfg}", "--minutes", "1", "--start", "2024-02-30"]),
    ("simulate", "--speed", ["simulate", "--config", "{cfg}", "--minutes", "1", "--speed", "-2"]),
    ("simulate", "--duplicates", ["simulate", "--config", "{cfg}", "--minutes", "1", "--duplicates", "1.5"]),
    ("simulate", "--garbage", ["simulate", "--config", "{cfg}", "--minutes", "1", "--garbage", "-0.1"]),
    ("simulate", "--out", ["simulate", "--config", "{cfg}", "--minutes", "1", "--speed", "0", "--out",
                           "{file}/sim.nmea"]),
    ("simulate", "--tcp-listen", ["simulate", "--config", "{cfg}", "--minutes", "1", "--tcp-listen", "127.0.0.1:99999"]),
    ("simulate", "--udp", ["simulate", "--config", "{cfg}", "--minutes", "1", "--udp", "nohost"]),
    ("decode", "paths", ["decode", "--config", "{cfg}", "{tmp}/missing.nmea"]),
    ("decode", "--stats", ["decode", "--config", "{cfg}", "{nmea}", "--stats", "{file}/stats.json"]),
    ("decode", "--keep-rejects", ["decode", "--config", "{cfg}", "{nmea}", "--keep-rejects", "{file}/rejects.jsonl"]),
    ("decode", "--config", ["decode", "--config", "{tmp}/missing.toml", "{nmea}"]),
    ("decode", "--decoder", ["decode", "--config", "{cfg}", "{nmea}", "--decoder", "fastest"]),
    ("point-cloud", "file", ["point-cloud", "--config", "{cfg}", "{tmp}/missing.csv", "--radius", "1"]),
    ("point-cloud", "--radius", ["point-cloud", "--config", "{cfg}", "{csv}", "--radius", "ten"]),
    ("point-cloud", "--radius-column", ["point-cloud", "--config", "{cfg}", "{csv}", "--radius-column", "r"]),
    ("point-cloud", "--x-column", ["point-cloud", "--config", "{cfg}", "{csv}", "--radius", "1", "--x-column", "lon"]),
    ("point-cloud", "--y-column", ["point-cloud", "--config", "{cfg}", "{csv}", "--radius", "1", "--y-column", "lat"]),
    ("point-cloud", "--config", ["point-cloud", "--config", "{tmp}/missing.toml", "{csv}", "--radius", "1"]),
    ("deda", "model", ["deda", "--config", "{cfg}", "{tmp}/missing.ply", "{xyz}", "--radius", "1"]),
    ("deda", "test", ["deda", "--config", "{cfg}", "{xyz}", "{tmp}/missing.xyz", "--radius", "1"]),
    ("deda", "--radius", ["deda", "--config", "{cfg}", "{xyz}", "{xyz}", "--radius", "-2"]),
    ("deda", "--per-point", ["deda", "--config", "{cfg}", "{xyz}", "{xyz}", "--radius", "1", "--per-point",
                             "{file}/q.csv"]),
    ("deda", "--png", ["deda", "--config", "{cfg}", "{xyz}", "{xyz}", "--radius", "1", "--png", "{file}/q.png"]),
    ("deda", "--config", ["deda", "--config", "{tmp}/missing.toml", "{xyz}", "{xyz}", "--radius", "1"]),
    ("coastline", "--config", ["coastline", "--config", "{tmp}/missing.toml", "--area", "messina"]),
    ("coastline", "--area", ["coastline", "--config", "{cfg}", "--area", "atlantis", "--out", "{tmp}/coast"]),
    ("coastline", "--source", ["coastline", "--config", "{cfg}", "--area", "messina", "--source", "{tmp}/none.json",
                               "--out", "{tmp}/coast"]),
    ("coastline", "--out", ["coastline", "--config", "{cfg}", "--area", "messina", "--out", "{file}/coast"]),
    ("coastline", "--margin", ["coastline", "--config", "{cfg}", "--area", "messina", "--margin", "-1",
                               "--out", "{tmp}/coast"]),
]


def _value_options(parser: argparse.ArgumentParser) -> set[str]:
    """Options that take a value (long name) and positional arguments (dest), without -h, -v, -q and flags."""
    out = set()
    for action in parser._actions:
        if action.nargs == 0 or isinstance(action, argparse._HelpAction):
            continue
        if not action.option_strings:
            out.add(action.dest)
        else:
            out.add(max(action.option_strings, key=len))
    return out


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_the_table_has_a_wrong_value_for_every_option_of_every_subcommand() -> None:
    expected = {(name, opt) for name, p in _subparsers().items() for opt in _value_options(p)}
    assert expected == {(cmd, opt) for cmd, opt, _ in CASES}


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    from ingest.simulate import simulate

    tmp = tmp_path_factory.mktemp("cli-options")
    cfg = config_files.write_config(tmp)
    nmea = tmp / "minute.nmea"
    lines = simulate(tuple(config_files.MESSINA_BBOX), ships=5, seed=3, start_ms=START_MS, duration_s=60.0)
    nmea.write_text("".join(line + "\n" for _, line in lines), encoding="ascii")
    csv = tmp / "cloud.csv"
    csv.write_text("x,y\n0,0\n3,4\n", encoding="utf-8")
    xyz = tmp / "cloud.xyz"
    xyz.write_text("".join(f"{i % 3} {i // 3 % 3} {i // 9}\n" for i in range(27)), encoding="utf-8")
    plain = tmp / "plain.txt"
    plain.write_text("a plain file\n", encoding="utf-8")
    return {"cfg": str(cfg), "nmea": str(nmea), "csv": str(csv), "xyz": str(xyz), "file": str(plain),
            "tmp": str(tmp)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def deci(argv: list[str], cwd: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT), "MPLBACKEND": "Agg"}
    env.pop("DECI_CONFIG", None)
    return subprocess.run([sys.executable, "-m", "service", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout_s, check=False)


def assert_one_line_error(proc: subprocess.CompletedProcess[str], command: str) -> str:
    """The process failed with status 2 and one ``deci COMMAND: error: ...`` line, no traceback."""
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    errors = [ln for ln in proc.stderr.splitlines() if ": error: " in ln]
    assert len(errors) == 1, proc.stderr
    assert errors[0].startswith(f"deci {command}: error: "), proc.stderr
    assert proc.stderr.rstrip("\n").splitlines()[-1] == errors[0], proc.stderr
    return errors[0]


def deci_in_process(argv: list[str], cwd: str, capfd, monkeypatch) -> subprocess.CompletedProcess[str]:
    """``service.cli.main(argv)`` here, as the process would run it: its exit status and output."""
    from service.cli import main

    monkeypatch.chdir(cwd)
    monkeypatch.delenv("DECI_CONFIG", raising=False)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    capfd.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's errors
        code = exc.code if isinstance(exc.code, int) else 2
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess(argv, code, out, err)


FIRST_OF_EACH = {next(i for i, (c, _, _) in enumerate(CASES) if c == cmd) for cmd, _, _ in CASES}
"""The cases run as a real process: the first of each command."""


@pytest.mark.parametrize(("case", "command", "option", "argv"), [(i, *c) for i, c in enumerate(CASES)],
                         ids=[f"{c} {o}" for c, o, _ in CASES])
def test_a_wrong_value_is_one_error_line_and_exit_2(files, case, command, option, argv, capfd, monkeypatch) -> None:
    values = {**files, "port": str(free_port())}
    formatted = [a.format(**values) for a in argv]
    if case in FIRST_OF_EACH:
        proc = deci(formatted, cwd=files["tmp"])
    else:
        proc = deci_in_process(formatted, files["tmp"], capfd, monkeypatch)
    line = assert_one_line_error(proc, command)
    # The line names the option or repeats the wrong value (a positional argument: the path).
    wrong = argv[argv.index(option) + 1] if option.startswith("-") else next(a for a in argv if "missing" in a)
    assert option in line or wrong.format(**values) in line, line


@pytest.mark.parametrize("argv", [[], ["nosuch"], ["-v"], ["--verbose=x", "decode"]], ids=repr)
def test_a_wrong_command_line_before_any_subcommand_is_one_error_line(tmp_path, argv) -> None:
    proc = deci(argv, cwd=str(tmp_path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("deci: error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.rstrip().endswith("(see deci --help)")
