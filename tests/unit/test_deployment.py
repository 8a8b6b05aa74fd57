"""The deployment files, checked without a container engine: docker/compose.yaml, docker/Dockerfile.

The compose file is read with PyYAML (anchors and merge keys resolved as
compose resolves them) and its ``${VAR:-default}`` values filled with their
defaults; the checks are what would break a deployment: a service or a health
check missing, a dependency on PostgreSQL that does not wait for it, an
undeclared volume, a setting that the service would refuse, and an environment
variable of the settings that the documentation does not name. The list of
variables comes from walking the pydantic model of ``service/settings.py``.
"""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic import BaseModel
from sqlalchemy.engine import make_url

from service.cli import build_parser
from service.settings import ENV_PREFIX, Settings, load_settings

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
DECI_SERVICES = ("worker", "api", "report")
ALL_SERVICES = ("postgres", *DECI_SERVICES, "proxy")
API_PORT = 8000

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def interpolate(value: Any) -> Any:
    """A compose value with every ``${VAR:-default}`` replaced by its default (``$$`` is a ``$``)."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: m.group(2) or "", value.replace("$$", "\0")).replace("\0", "$")
    if isinstance(value, list):
        return [interpolate(v) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v) for k, v in value.items()}
    return value


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def services(compose) -> dict[str, dict[str, Any]]:
    return {name: interpolate(svc) for name, svc in compose["services"].items()}


def env_of(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def command_of(service: dict[str, Any]) -> list[str]:
    cmd = service["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else list(cmd)


# --------------------------------------------------------------------------- compose.yaml


def test_every_service_exists_with_an_image_or_a_build(services):
    assert set(ALL_SERVICES) <= set(services), sorted(services)
    for name, svc in services.items():
        assert svc.get("image") or svc.get("build"), name
        if "build" in svc:
            context = (DOCKER / svc["build"]["context"]).resolve()
            assert context == ROOT, name
            assert (context / svc["build"]["dockerfile"]).resolve() == DOCKERFILE, name


def test_the_deci_services_run_real_deci_commands(services):
    parser = build_parser()
    expected = {"worker": "ingest", "api": "serve"}
    for name, command in expected.items():
        cmd = command_of(services[name])
        if cmd[:2] == ["sh", "-c"]:
            cmd = shlex.split(cmd[2].removeprefix("exec "))
        assert cmd[0] == "deci" and cmd[1] == command, (name, cmd)
        assert isinstance(parser.parse_args(cmd[1:]), argparse.Namespace)
    serve = parser.parse_args(command_of(services["api"])[1:])
    assert (serve.host, serve.port) == ("0.0.0.0", API_PORT)  # reachable from the proxy
    script = command_of(services["report"])[2]
    line = next(ln.strip() for ln in script.splitlines() if ln.strip().startswith("deci report"))
    args = shlex.split(line.replace('"$area"', "messina").replace('"$month"', "2026-01"))
    report = parser.parse_args(args[1:])
    assert (report.area, report.month) == ("messina", "2026-01")
    assert report.out.startswith("/srv/deci/reports/")


def test_long_running_services_have_a_healthcheck_or_say_why_not(services):
    for name, svc in services.items():
        check = svc.get("healthcheck")
        assert check is not None, f"{name}: add a healthcheck, or disable it with x-healthcheck-disabled: <reason>"
        if check.get("disable"):
            reason = svc.get("x-healthcheck-disabled", "")
            assert len(reason.split()) >= 5, f"{name}: healthcheck disabled without a reason"
        else:
            assert check["test"][0] in ("CMD", "CMD-SHELL") and len(check["test"]) >= 2, name
            assert check.get("interval") and check.get("timeout") and check.get("retries"), name


def test_the_api_healthcheck_hits_healthz_on_its_own_port(services):
    test = " ".join(services["api"]["healthcheck"]["test"])
    assert f"http://127.0.0.1:{API_PORT}/healthz" in test
    proxy = " ".join(services["proxy"]["healthcheck"]["test"])
    assert f"127.0.0.1:{API_PORT}/healthz" in proxy


def test_postgres_has_a_healthcheck_and_everything_waits_for_it(services):
    assert "pg_isready" in " ".join(services["postgres"]["healthcheck"]["test"])
    for name in DECI_SERVICES:
        dep = services[name]["depends_on"]["postgres"]
        assert dep["condition"] == "service_healthy", name
        assert dep.get("required", True) is True, name
    assert services["proxy"]["depends_on"]["api"]["condition"] == "service_healthy"


def test_two_api_replicas_behind_one_port(services):
    api, proxy = services["api"], services["proxy"]
    assert api["deploy"]["replicas"] >= 2
    assert "ports" not in api  # replicas cannot share a host port: the proxy publishes one
    assert [str(p) for p in api["expose"]] == [str(API_PORT)]
    published = [p for name, svc in services.items() for p in svc.get("ports", [])]
    assert published == proxy["ports"] and len(published) == 1
    host_ip, host_port, container_port = published[0].split(":")
    assert host_ip == "127.0.0.1" and int(host_port) == API_PORT and int(container_port) == API_PORT
    mounts = [v.split(":") for v in proxy["volumes"]]
    conf = next((DOCKER / src).resolve() for src, dst, *_ in mounts if dst.startswith("/etc/nginx/"))
    text = conf.read_text(encoding="utf-8")
    assert re.search(rf"^\s*listen {API_PORT};", text, re.M)
    # the service name looked up again at run time (Docker's DNS), so every replica gets requests
    assert re.search(r"^\s*resolver 127\.0\.0\.11\b", text, re.M)
    target = re.search(r"set \$(\w+) (http://[^;]+);", text)
    assert target and target.group(2) == f"http://api:{API_PORT}"
    assert re.search(rf"proxy_pass \${target.group(1)};", text)
    assert "proxy_buffering off;" in text  # the live feed (SSE) is not held back


def test_the_replicas_share_postgresql_not_a_sqlite_file(services):
    for name in DECI_SERVICES:
        url = make_url(env_of(services[name])["DECI_STORE__DATABASE_URL"])
        assert (url.get_backend_name(), url.get_driver_name(), url.host) == ("postgresql", "psycopg", "postgres"), name
        pg_env = env_of(services["postgres"])
        assert (url.username, url.password, url.database) == (
            pg_env["POSTGRES_USER"], pg_env["POSTGRES_PASSWORD"], pg_env["POSTGRES_DB"]), name


def test_each_service_environment_is_accepted_by_the_settings(services):
    for name in DECI_SERVICES:
        env = env_of(services[name])
        assert env["DECI_CONFIG"] == "/srv/deci/config/default.toml"
        settings = load_settings(ROOT / "config" / "default.toml", environ=env)
        assert settings.store.database_url == env["DECI_STORE__DATABASE_URL"]
    assert load_settings(ROOT / "config" / "default.toml", environ=env_of(services["api"])).api.api_keys == ()


def test_volumes_are_declared_and_mounted_where_the_image_keeps_data(compose, services):
    declared = set(compose["volumes"])
    used = set()
    for name, svc in services.items():
        for spec in svc.get("volumes", []):
            source, target = spec.split(":")[:2]
            if source.startswith((".", "/")):
                assert (DOCKER / source).exists(), (name, source)  # a bind mount of a file in docker/
            else:
                assert source in declared, (name, source)
                used.add(source)
    assert used == declared
    for name in DECI_SERVICES:
        targets = {v.split(":")[1] for v in services[name]["volumes"]}
        assert {"/srv/deci/var", "/srv/deci/reports"} <= targets, name
    assert services["postgres"]["volumes"] == ["deci-pg:/var/lib/postgresql/data"]


def settings_env_vars(model: type[BaseModel] = Settings, prefix: str = ENV_PREFIX) -> list[str]:
    """Every ``DECI_<SECTION>__<KEY>`` the settings read, from the pydantic model's fields."""
    names = []
    for field, info in model.model_fields.items():
        if model is Settings and field in ("areas", "config_path"):  # not settable from the environment
            continue
        name = f"{prefix}{field.upper()}"
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            names += settings_env_vars(ann, name + "__")
        else:
            names.append(name)
    return names


def test_every_environment_variable_of_the_settings_is_documented():
    names = settings_env_vars() + ["DECI_CONFIG"]
    assert "DECI_STORE__DATABASE_URL" in names and "DECI_INGEST__COLUMNS__TIME" in names
    assert len(names) > 40
    docs = (ROOT / "README.md").read_text(encoding="utf-8") + (DOCKER / "README.md").read_text(encoding="utf-8")
    missing = [n for n in names if not re.search(rf"\b{n}\b", docs)]
    assert missing == [], f"document these in README.md or docker/README.md: {missing}"


def test_the_settings_read_each_documented_name():
    # the walk above is the loader's view: each name really sets its key
    for name in settings_env_vars():
        section, *path = name.removeprefix(ENV_PREFIX).lower().split("__")
        field: Any = Settings.model_fields[section].annotation
        for key in path:
            assert key in field.model_fields, name
            field = field.model_fields[key].annotation


# --------------------------------------------------------------------------- Dockerfile


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = DOCKERFILE.read_text(encoding="utf-8").replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile_slim_python_non_root_with_healthcheck():
    steps = dockerfile_instructions()
    kinds = [k for k, _ in steps]
    base = [arg for k, arg in steps if k == "FROM"]
    assert len(base) == 1, base
    # FROM ${BASE_IMAGE}: the default of its ARG is the official slim image (a local base may replace it)
    args = dict(arg.partition("=")[::2] for k, arg in steps[: kinds.index("FROM")] if k == "ARG")
    named = re.fullmatch(r"\$\{?(\w+)\}?", base[0])
    image = args.get(named.group(1), "") if named else base[0]
    assert re.fullmatch(r"python:3\.(1[1-9])-slim(-\w+)?", image), (base, args)
    users = [arg for k, arg in steps if k == "USER"]
    assert users and users[-1] not in ("root", "0") and not users[-1].startswith(("root:", "0:"))
    assert kinds.index("USER") > max(i for i, k in enumerate(kinds) if k == "RUN")  # runs as it
    check = next(arg for k, arg in steps if k == "HEALTHCHECK")
    assert f"http://127.0.0.1:{API_PORT}/healthz" in check and "CMD" in check
    cmd = next(arg for k, arg in reversed(steps) if k == "CMD")
    assert cmd.startswith('["deci", "serve"') and f'"{API_PORT}"' in cmd


def test_dockerfile_installs_the_package_from_the_repository():
    steps = dockerfile_instructions()
    copies = [arg.split() for k, arg in steps if k == "COPY"]
    sources = [src for args in copies for src in args[:-1] if not src.startswith("--")]
    assert {"pyproject.toml", "ingest", "service", "config"} <= set(sources)
    for src in sources:
        assert (ROOT / src).exists(), f"COPY {src}: not in the repository"
    install = [i for i, (k, arg) in enumerate(steps) if k == "RUN" and re.search(r"\bpip install \.(\s|$)", arg)]
    assert install, "the image must pip install the project itself (pip install .)"
    copied_before = {src for args in copies[: sum(1 for k, _ in steps[: install[0]] if k == "COPY")] for src in args[:-1]}
    assert {"pyproject.toml", "ingest", "service"} <= copied_before
    # the build context's ignore file keeps what the COPY lines need
    ignore = (DOCKER / "Dockerfile.dockerignore").read_text(encoding="utf-8").splitlines()
    kept = {ln[1:].strip().rstrip("/") for ln in ignore if ln.startswith("!")}
    assert set(sources) <= kept, set(sources) - kept


# --------------------------------------------------------------------------- replica header


def test_every_http_response_names_its_replica():
    # behind the proxy the replicas are told apart by this header (tests/deploy checks it through nginx)
    import asyncio
    import socket

    from service.api.app import ReplicaMiddleware

    sent: list[dict[str, Any]] = []

    async def app(scope, receive, send):
        await send({"type": "http.response.start", "status": 204, "headers": [(b"content-type", b"text/plain")]})
        await send({"type": "http.response.body", "body": b""})

    async def receive():
        return {"type": "http.request"}

    async def send(message):
        sent.append(message)

    asyncio.run(ReplicaMiddleware(app)({"type": "http"}, receive, send))
    asyncio.run(ReplicaMiddleware(app, replica="api-2")({"type": "http"}, receive, send))
    first, named = dict(sent[0]["headers"]), dict(sent[2]["headers"])
    assert first == {b"content-type": b"text/plain", b"x-deci-replica": socket.gethostname().encode()}
    assert named[b"x-deci-replica"] == b"api-2" and sent[1] == {"type": "http.response.body", "body": b""}
