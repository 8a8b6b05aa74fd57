"""A real PostgreSQL server for the tests, started with ``initdb`` and ``pg_ctl``.

Use it by importing the fixture into a test module::

    from tests.pgserver import postgres_url  # noqa: F401

``postgres_url`` (session scope) is the SQLAlchemy URL
(``postgresql+psycopg://postgres@127.0.0.1:PORT/deci``) of an empty database
on a throw-away server: a fresh cluster in a temporary folder, trust
authentication, listening on a free loopback port only, ``fsync`` off. The
server is stopped and its folder removed at the end of the session.
:func:`create_database` makes a further empty database on the same server for
a test that needs one of its own.

``new_store_url`` runs a test twice, on SQLite and on PostgreSQL: it is a
callable ``new_store_url(folder) -> URL`` of a new empty store (a SQLite file
``<folder>/var/deci.sqlite``, or a new database on the session's server), so
one test body covers both backends::

    from tests.pgserver import new_store_url, postgres_url  # noqa: F401

The tests skip, with the reason, when ``initdb``/``pg_ctl`` are not on the
PATH. Outside pytest (the benchmarks), :func:`running_server` starts the same
server as a context manager and raises :class:`PostgresUnavailable`. PostgreSQL refuses to run as root, so under root the server runs as an
unprivileged user (``nobody`` through ``runuser`` or ``setpriv``).
"""

from __future__ import annotations

import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest

START_TIMEOUT_S = 60
_counter = itertools.count(1)


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server can be started here (the message says why); tests skip on it."""


class PostgresFailed(RuntimeError):
    """initdb or pg_ctl ran and failed (the message carries their output); tests fail on it."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _as_user_prefix() -> tuple[list[str], tuple[int, int] | None]:
    """Command prefix that runs the server tools unprivileged, and the (uid, gid) to own its files."""
    if os.geteuid() != 0:
        return [], None
    try:
        user = pwd.getpwnam("nobody")
    except KeyError:
        raise PostgresUnavailable(
            "PostgreSQL refuses to run as root and there is no 'nobody' user to run it as"
        ) from None
    if shutil.which("runuser"):
        return ["runuser", "-u", "nobody", "--"], (user.pw_uid, user.pw_gid)
    if shutil.which("setpriv"):
        return [
            "setpriv",
            f"--reuid={user.pw_uid}",
            f"--regid={user.pw_gid}",
            "--clear-groups",
            "--",
        ], (user.pw_uid, user.pw_gid)
    raise PostgresUnavailable(
        "PostgreSQL refuses to run as root and neither runuser nor setpriv is available"
    )


def _run(cmd: list[str], *, timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout_s, cwd="/", check=False
    )


def create_database(server_url: str, name: str | None = None) -> str:
    """Create an empty database on the server of ``server_url``; returns its URL."""
    import psycopg
    from sqlalchemy.engine import make_url

    url = make_url(server_url)
    name = name or f"deci_{os.getpid()}_{next(_counter)}"
    with psycopg.connect(
        host=url.host, port=url.port, user=url.username, dbname="postgres", autocommit=True
    ) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return url.set(database=name).render_as_string(hide_password=False)


@contextmanager
def running_server() -> Iterator[str]:
    """A throw-away PostgreSQL server while the block runs; yields the URL of its ``postgres`` database.

    Raises
    ------
    PostgresUnavailable
        ``initdb``/``pg_ctl`` are not on the PATH, or there is no way to run them unprivileged.
    PostgresFailed
        The server could not be initialised or started (their output in the message).
    """
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if not initdb or not pg_ctl:
        raise PostgresUnavailable(
            "PostgreSQL server binaries initdb/pg_ctl not on PATH (install postgresql to run these tests)"
        )
    prefix, owner = _as_user_prefix()
    root = Path(tempfile.mkdtemp(prefix="deci-pg-"))
    if owner is not None:
        os.chown(root, *owner)
    data = root / "data"
    port = _free_port()
    started = False
    try:
        done = _run(
            [
                *prefix,
                initdb,
                "-D",
                str(data),
                "-A",
                "trust",
                "-U",
                "postgres",
                "-E",
                "UTF8",
                "--no-sync",
            ],
            timeout_s=START_TIMEOUT_S,
        )
        if done.returncode != 0:
            raise PostgresFailed(f"initdb failed ({done.returncode}): {done.stderr.strip()[-800:]}")
        options = (
            f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off "
            "-c synchronous_commit=off -c full_page_writes=off -c max_connections=100"
        )
        done = _run(
            [
                *prefix,
                pg_ctl,
                "-D",
                str(data),
                "-o",
                options,
                "-l",
                str(root / "server.log"),
                "-w",
                "-t",
                str(START_TIMEOUT_S),
                "start",
            ],
            timeout_s=START_TIMEOUT_S + 10,
        )
        log = (
            (root / "server.log").read_text(errors="replace")
            if (root / "server.log").exists()
            else ""
        )
        if done.returncode != 0:
            raise PostgresFailed(
                f"pg_ctl start failed ({done.returncode}): {done.stderr.strip()} {log[-800:]}"
            )
        started = True
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"
    finally:
        if started:
            stop = _run(
                [*prefix, pg_ctl, "-D", str(data), "-m", "fast", "-w", "-t", "30", "stop"],
                timeout_s=40,
            )
            if stop.returncode != 0:
                _run(
                    [*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "-w", "-t", "30", "stop"],
                    timeout_s=40,
                )
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """URL of an empty database on a PostgreSQL server private to this test session."""
    with ExitStack() as stack:
        try:
            url = stack.enter_context(running_server())
        except PostgresUnavailable as exc:
            pytest.skip(str(exc))
        except PostgresFailed as exc:
            pytest.fail(str(exc))
        yield create_database(url, "deci")

BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
"""The two SQL backends, as fixture parameters (PostgreSQL ones carry the ``postgres`` mark)."""


@pytest.fixture(params=BACKENDS)
def new_store_url(request: pytest.FixtureRequest) -> Callable[[Path], str]:
    """``new_store_url(folder)``: URL of a new empty store, on SQLite then on PostgreSQL."""
    if request.param == "sqlite":
        return lambda folder: f"sqlite:///{Path(folder) / 'var' / 'deci.sqlite'}"
    server = request.getfixturevalue("postgres_url")
    return lambda folder: create_database(server)
