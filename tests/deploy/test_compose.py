"""docker/compose.yaml built and run for real with podman, checked from outside the containers.

``make deploy-test`` installs what is missing (Debian's podman, runc and debootstrap;
podman-compose from PyPI), builds the images where no registry is reachable
(``docker/local/build-images.sh``: a debootstrapped Debian base, PostgreSQL and nginx from
Debian's packages, the project's image from ``docker/Dockerfile`` on that base) and runs this
module. It starts every service of the compose file under its own project name (its own
containers, network and volumes), publishes the proxy on 127.0.0.1 only, and talks to nothing
but that port and its own containers. The database is read with ``psql`` inside the
``postgres`` container: that is the ground truth the API's answers are checked against.

Without podman (or podman-compose) the module is skipped with the reason.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker" / "compose.yaml"
BUILD_SCRIPT = ROOT / "docker" / "local" / "build-images.sh"
CONTAINERS_CONF = Path(__file__).with_name("containers.conf")
PROJECT = "decideploytest"
AREA = "messina"  # the simulator's area (the first configured one)
# The simulated feed in real time (a minute closes every 60 s): a live worker rejects reports
# stamped after the wall clock (future_time), so a faster feed would outrun it.
IMAGES = {
    "DECI_IMAGE": "localhost/deci:latest",
    "DECI_BASE_IMAGE": "localhost/deci-base:bookworm",
    "DECI_POSTGRES_IMAGE": "localhost/deci-postgres:bookworm",
    "DECI_NGINX_IMAGE": "localhost/deci-nginx:bookworm",
}
IMAGE_UID = 10001  # docker/Dockerfile: useradd --uid 10001 deci

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]


def _podman_compose() -> list[str] | None:
    exe = Path(sys.executable).with_name("podman-compose")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("podman-compose")
    return [found] if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Stack:
    """The compose project: podman and podman-compose calls, the proxy's URL, psql in the database."""

    def __init__(self, compose: list[str], port: int, token: str) -> None:
        self.compose = compose
        self.port = port
        self.token = token
        self.env = {
            **os.environ,
            "CONTAINERS_CONF": os.environ.get("CONTAINERS_CONF", str(CONTAINERS_CONF)),
            **IMAGES,
            "DECI_PORT": str(port),
            "DECI_API_KEYS": hashlib.sha256(token.encode()).hexdigest(),
            "DECI_INGEST_ARGS": "--source sim",
            "POSTGRES_PASSWORD": secrets.token_hex(12),
        }
        self.base = f"http://127.0.0.1:{port}"

    # ---------------------------------------------------------------- engine

    def podman(self, *args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["podman", *args], env=self.env, capture_output=True, text=True,
                              check=check, timeout=timeout)

    def compose_run(self, *args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
        cmd = [*self.compose, "-p", PROJECT, "-f", str(COMPOSE_FILE), *args]
        done = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
        if done.returncode != 0:
            raise AssertionError(f"{' '.join(cmd)}: exit {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
        return done

    def containers(self, service: str, *, all_states: bool = False) -> list[dict[str, Any]]:
        args = ["ps", "--format", "json", "--filter", f"label=io.podman.compose.project={PROJECT}",
                "--filter", f"label=com.docker.compose.service={service}"]
        out = self.podman(*args, *(["-a"] if all_states else [])).stdout
        return sorted(json.loads(out or "[]"), key=lambda c: c["Names"][0])

    def names(self, service: str) -> list[str]:
        return [c["Names"][0] for c in self.containers(service)]

    def inspect(self, name: str) -> dict[str, Any]:
        return json.loads(self.podman("inspect", name).stdout)[0]

    def logs(self, service: str) -> str:
        return "\n".join(self.podman("logs", "--tail", "40", n, check=False).stderr for n in self.names(service))

    def volume_dir(self, volume: str) -> Path:
        return Path(self.podman("volume", "inspect", "--format", "{{.Mountpoint}}", f"{PROJECT}_{volume}").stdout.strip())

    # ---------------------------------------------------------------- database and API

    def psql(self, sql: str) -> list[list[str]]:
        pg = self.names("postgres")[0]
        out = self.podman("exec", pg, "psql", "-U", "deci", "-d", "deci", "-At", "-F", "\t", "-c", sql).stdout
        return [line.split("\t") for line in out.splitlines() if line]

    def stored_minutes(self) -> list[int]:
        """Every stored minute of the area, as UTC epoch seconds, oldest first (read in PostgreSQL)."""
        rows = self.psql(f"SELECT extract(epoch FROM minute)::bigint FROM minutes WHERE area = '{AREA}' ORDER BY minute")
        return [int(r[0]) for r in rows]

    def get(self, path: str, **kw: Any) -> httpx.Response:
        headers = {"Authorization": f"Bearer {self.token}", **kw.pop("headers", {})}
        return httpx.get(self.base + path, headers=headers, timeout=kw.pop("timeout", 10.0), **kw)

    def wait_ready(self, timeout_s: float = 300) -> httpx.Response:
        deadline = time.monotonic() + timeout_s
        last: object = None
        while time.monotonic() < deadline:
            try:
                r = self.get("/readyz")
                if r.status_code == 200:
                    return r
                last = (r.status_code, r.text[:300])
            except httpx.HTTPError as exc:
                last = exc
            time.sleep(2)
        raise AssertionError(f"/readyz through the proxy not 200 within {timeout_s:g} s: {last}\n"
                             f"{self.logs('api')}\n{self.logs('worker')}\n{self.logs('proxy')}")

    def wait_minutes(self, more_than: int, timeout_s: float = 200) -> list[int]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            stored = self.stored_minutes()
            if len(stored) > more_than:
                return stored
            time.sleep(2)
        raise AssertionError(f"no more than {more_than} minutes stored within {timeout_s:g} s\n{self.logs('worker')}")

    def healthcheck(self, name: str) -> str:
        """Run the container's healthcheck now and return the state podman records."""
        self.podman("healthcheck", "run", name, check=False, timeout=60)
        state = self.inspect(name)["State"]
        health = state.get("Health") or state.get("Healthcheck") or {}
        return str(health.get("Status", ""))


def contiguous(minutes: list[int]) -> list[tuple[int, int]]:
    """The gaps of a sorted list of minute starts: pairs of neighbours further apart than 60 s."""
    return [(a, b) for a, b in zip(minutes, minutes[1:], strict=False) if b - a != 60]


@pytest.fixture(scope="module")
def stack() -> Iterator[Stack]:
    if shutil.which("podman") is None:
        pytest.skip("podman is not installed (make deploy-test installs Debian's podman, runc and debootstrap "
                    "where apt-get can): the container deployment is not tested")
    compose = _podman_compose()
    if compose is None:
        pytest.skip("podman-compose is not installed (make deploy-test installs it from PyPI)")
    s = Stack(compose, _free_port(), secrets.token_urlsafe(16))
    missing = [img for img in IMAGES.values() if s.podman("image", "exists", img, check=False).returncode != 0]
    if missing:
        subprocess.run(["sh", str(BUILD_SCRIPT)], env=s.env, check=True, timeout=3600)
    s.compose_run("down", "-v", timeout=300)  # leftovers of an earlier run
    s.compose_run("up", "-d")
    try:
        yield s
    finally:
        s.compose_run("down", "-v", timeout=300)


# The tests run in this order on one stack (pytest keeps the order of the file).


def test_readyz_through_the_proxy(stack):
    r = stack.wait_ready()
    body = r.json()
    assert body["areas"][AREA]["fresh"] is True
    assert stack.get("/readyz", headers={"Authorization": ""}).status_code in (401, 403)  # keys are on


def test_both_api_replicas_answer_through_the_one_port(stack):
    names = stack.names("api")
    assert len(names) == 2, names
    hostnames = {stack.inspect(n)["Config"]["Hostname"] for n in names}
    assert len(hostnames) == 2
    seen: set[str] = set()
    for _ in range(40):
        r = stack.get("/healthz")
        assert r.status_code == 200
        seen.add(r.headers["x-deci-replica"])
        if seen == hostnames:
            break
        time.sleep(0.2)  # nginx re-resolves `api` every 10 s; round-robin over what it has
    assert seen == hostnames


def test_the_worker_writes_minutes_that_live_serves(stack):
    stored = stack.wait_minutes(0)
    r = stack.get(f"/api/v1/areas/{AREA}/live")
    assert r.status_code == 200, r.text
    live = r.json()
    served = int(datetime.fromisoformat(live["minute"]).timestamp())
    after = stack.stored_minutes()
    assert served in after and served >= stored[-1]  # the newest, at least as new as before the request
    n_ships = stack.psql(f"SELECT n_ships FROM minutes WHERE area = '{AREA}' "
                         f"AND extract(epoch FROM minute)::bigint = {served}")
    assert live["n_ships"] == int(n_ships[0][0]) > 0


def test_sse_passes_through_the_proxy_unbuffered(stack):
    ids: list[int] = []
    arrived: list[float] = []
    started = time.monotonic()
    with httpx.stream("GET", f"{stack.base}/api/v1/areas/{AREA}/stream", timeout=100.0,
                      headers={"Authorization": f"Bearer {stack.token}", "Accept": "text/event-stream"}) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("id: "):
                ids.append(int(datetime.fromisoformat(line[4:]).timestamp()))
                arrived.append(time.monotonic() - started)
                if len(ids) == 2:
                    break
    # an endless stream: buffered, nothing would arrive; unbuffered, the newest stored minute at
    # once and the next one as it closes (one a minute)
    assert ids == sorted(set(ids)) and len(ids) == 2
    assert arrived[0] < 10 and arrived[1] < 90
    stored = set(stack.stored_minutes())
    assert set(ids) <= stored


def test_the_report_job_writes_its_files_to_the_reports_volume(stack):
    month_rows = stack.psql(f"SELECT local_month FROM minutes WHERE area = '{AREA}' ORDER BY minute DESC LIMIT 1")
    month = month_rows[0][0]
    count_sql = f"SELECT count(*) FROM minutes WHERE area = '{AREA}' AND local_month = '{month}'"
    before = int(stack.psql(count_sql)[0][0])
    stack.compose_run("run", "--rm", "report", "deci", "report", "--area", AREA, "--month", month,
                      "--out", "/srv/deci/reports/{area}/{period}")
    after = int(stack.psql(count_sql)[0][0])
    folder = stack.volume_dir("deci-reports") / AREA / month
    files = {p.name for p in folder.iterdir()}
    assert {"report.json", "report.csv", "report.html", "daily_trend.png"} <= files, files
    report = json.loads((folder / "report.json").read_text(encoding="utf-8"))
    assert before <= report["total"]["minutes"] <= after
    listing = stack.get(f"/api/v1/areas/{AREA}/reports").json()  # the API replicas mount the same volume
    assert {i["period"]: set(i["files"]) for i in listing["items"]}[month] >= files - {".attempted"}


def test_the_image_runs_as_its_unprivileged_user(stack):
    for service in ("api", "worker"):
        for name in stack.names(service):
            pid = stack.inspect(name)["State"]["Pid"]
            status = Path(f"/proc/{pid}/status").read_text(encoding="utf-8")
            uids = next(line.split()[1:] for line in status.splitlines() if line.startswith("Uid:"))
            assert {int(u) for u in uids} == {IMAGE_UID}, (name, uids)
            assert stack.podman("exec", name, "id", "-u").stdout.strip() == str(IMAGE_UID)


def test_the_healthchecks_report_healthy(stack):
    # podman here runs no healthcheck timers (they need systemd): each check is run once, by hand
    for service in ("postgres", "api", "proxy"):
        for name in stack.names(service):
            assert stack.healthcheck(name) == "healthy", (name, stack.inspect(name)["State"])
    # the image's own HEALTHCHECK (docker/Dockerfile), on the image run alone (SQLite, no port published)
    image = json.loads(stack.podman("image", "inspect", IMAGES["DECI_IMAGE"]).stdout)[0]
    check = image.get("Healthcheck") or image.get("HealthCheck") or (image.get("Config") or {}).get("Healthcheck") or {}
    assert "http://127.0.0.1:8000/healthz" in " ".join(check.get("Test", [])), check
    alone = f"{PROJECT}-alone"
    stack.podman("run", "-d", "--name", alone, IMAGES["DECI_IMAGE"])
    try:
        deadline = time.monotonic() + 90
        state = stack.healthcheck(alone)
        while state != "healthy" and time.monotonic() < deadline:
            time.sleep(3)
            state = stack.healthcheck(alone)
        assert state == "healthy", stack.podman("logs", alone, check=False).stderr[-2000:]
    finally:
        stack.podman("rm", "-f", "-v", "-t", "5", alone, check=False)  # -v: its anonymous volumes too


def test_killing_the_worker_loses_no_minute(stack):
    name = stack.names("worker")[0]
    before = stack.inspect(name)
    stored = stack.wait_minutes(1)
    os.kill(before["State"]["Pid"], 9)  # a crash, not a stop: the restart policy applies
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        now = stack.inspect(name)
        if now["State"]["Running"] and now["State"]["Pid"] != before["State"]["Pid"]:
            break
        time.sleep(1)
    else:
        raise AssertionError(f"worker not restarted: {stack.inspect(name)['State']}")
    assert now["RestartCount"] > before["RestartCount"]
    after = stack.wait_minutes(len(stack.stored_minutes()) + 1)  # it writes again after its restart
    assert set(stored) <= set(after)
    assert contiguous(after) == []  # every minute from the first to the newest, none lost at the kill


def test_down_then_up_keeps_every_minute(stack):
    kept = stack.stored_minutes()
    assert len(kept) >= 4
    stack.compose_run("down", timeout=300)  # containers and network go, the volumes stay
    assert stack.containers("postgres", all_states=True) == []
    stack.compose_run("up", "-d")
    stack.wait_ready()
    after = stack.wait_minutes(len(kept))
    assert set(kept) <= set(after)
    assert contiguous(after) == []  # the worker continued after the newest stored minute
    first = datetime.fromtimestamp(kept[0], UTC).isoformat()
    last = datetime.fromtimestamp(kept[-1] + 60, UTC).isoformat()  # end is exclusive
    page = stack.get(f"/api/v1/areas/{AREA}/minutes", params={"start": first, "end": last, "limit": 10000})
    assert page.status_code == 200, page.text
    served = [int(datetime.fromisoformat(m["minute"]).timestamp()) for m in page.json()["items"]]
    assert set(kept) <= set(served)
