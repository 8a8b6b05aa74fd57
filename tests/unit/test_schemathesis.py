"""Schemathesis against the API's own OpenAPI document, over real uvicorn on loopback.

A store filled with simulated minutes (two areas, a minute with ships) and a
report folder sit behind an app with an API key. For every operation of the
OpenAPI document, Hypothesis draws a fixed number of cases (derandomized, so
every run sends the same requests), valid and invalid ones, and each is sent
three times:

* with the key: no 5xx, the status code documented, the content type one of
  the documented ones, the body valid against the documented schema;
* without a key and with a wrong one: 401 in the one error shape.

The live feed (``/stream``) is endless and is left to the feed tests. The
default run draws ``EXAMPLES`` cases per operation; ``--run-slow`` draws
``SLOW_EXAMPLES``.
"""

from __future__ import annotations

import hashlib
import warnings
from datetime import UTC, datetime

import pytest
import requests

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    import schemathesis
    from hypothesis import HealthCheck, Phase, given, settings
    from schemathesis import GenerationMode
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi.checks import (
        content_type_conformance,
        response_schema_conformance,
        status_code_conformance,
    )

from service.api.app import create_app
from service.settings import load_settings
from tests.api_helpers import (
    Served,
    assert_api_error,
    fill_store,
    simulated_minutes,
    simulated_ships,
)

TOKEN = "schemathesis-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
AREAS = {"messina": "Europe/Rome", "solent": "Europe/London"}
EXAMPLES = 12
SLOW_EXAMPLES = 500
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
SKIPPED = ("/stream",)
MAY_BE_UNAVAILABLE = ("/readyz",)
"""Operations whose 503 is their documented answer (the simulated minutes are months old)."""
REQUEST_TIMEOUT_S = 20.0


class _Response:
    """The three fields :func:`assert_api_error` reads, from a schemathesis response."""

    def __init__(self, resp) -> None:
        self.status_code, self.text = resp.status_code, resp.text
        self.headers = {k.lower(): v[-1] for k, v in resp.headers.items()}  # schemathesis: name -> list

    def json(self):
        import json

        return json.loads(self.text)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("schemathesis")
    url = f"sqlite:///{root / 'deci.sqlite'}"
    frames = [simulated_minutes(a, datetime(2026, 2, 27, tzinfo=UTC), datetime(2026, 3, 2, tzinfo=UTC), seed=i)
              for i, a in enumerate(AREAS)]
    import pandas as pd

    minutes = pd.concat(frames, ignore_index=True)
    ships = simulated_ships("messina", datetime(2026, 3, 1, 12, tzinfo=UTC), 12)
    fill_store(url, minutes, AREAS, ships).dispose()
    report = root / "reports" / "messina" / "2026-03"
    report.mkdir(parents=True)
    (report / "report.html").write_text("<!doctype html><title>report</title>", encoding="utf-8")
    (report / "report.json").write_text('{"area": "messina"}\n', encoding="utf-8")
    base = load_settings()
    app = create_app(base.with_overrides(
        store={"database_url": url, "data_dir": str(root)},
        api={"api_keys": [hashlib.sha256(TOKEN.encode()).hexdigest()], "reports_dir": str(root / "reports"),
             "max_range_days": 400},
        areas=[a.model_dump() for a in base.areas if a.name in AREAS],
    ))
    with Served(app) as server:
        yield app, server


def _operations(app, base_url: str):
    schema = schemathesis.openapi.from_dict(app.openapi())
    schema.config.update(base_url=base_url)
    ops = [r.ok() for r in schema.get_all_operations()]
    return [op for op in ops if not op.path.endswith(SKIPPED)]


def _send(case, session, *, protected: bool) -> int:
    """One case with the key (validated), then without and with a wrong key (401); returns requests sent."""
    kw = {"session": session, "timeout": REQUEST_TIMEOUT_S}
    resp = case.call(headers=AUTH, **kw)
    if case.operation.path in MAY_BE_UNAVAILABLE and resp.status_code == 503:  # documented: a stale store
        assert_api_error(_Response(resp), 503, "not_ready")
        case.validate_response(resp, checks=CHECKS[1:], headers=AUTH)
    else:
        case.validate_response(resp, checks=CHECKS, headers=AUTH)
    sent = 1
    for headers in ({"Authorization": "Bearer wrong-token"}, {}) if protected else ():
        assert_api_error(_Response(case.call(headers=headers, **kw)), 401, "unauthorized")
        sent += 1
    return sent


def _run(strategy, examples: int, session, protected: bool, sent: list[int]) -> None:
    """``examples`` derandomized cases of one strategy through :func:`_send`."""

    @given(case=strategy)
    @settings(max_examples=examples, derandomize=True, database=None, deadline=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    def check(case) -> None:
        sent[0] += _send(case, session, protected=protected)

    check()


def _fuzz(app, server, examples: int) -> int:
    """Every operation, ``examples`` cases in each generation mode; returns the requests sent."""
    sent = [0]
    ops = _operations(app, server.base)
    assert len(ops) >= 12, [op.path for op in ops]
    document = app.openapi()
    with requests.Session() as session:
        for op in ops:
            spec = document["paths"][op.path][op.method.lower()]
            protected = bool(spec.get("security"))
            modes = [GenerationMode.POSITIVE] + ([GenerationMode.NEGATIVE] if spec.get("parameters") else [])
            for mode in modes:  # an operation without parameters has no invalid request to draw

                _run(op.as_strategy(generation_mode=mode), examples, session, protected, sent)
    return sent[0]


def test_schemathesis_finds_no_5xx_and_no_schema_violation(served):
    app, server = served
    sent = _fuzz(app, server, EXAMPLES)
    assert sent >= 12 * 3  # every case of a protected operation sent three times, of /healthz once


@pytest.mark.slow
@pytest.mark.timeout(1800)  # minutes on a busy machine: past the default 300 s
def test_schemathesis_long_run(served):
    app, server = served
    assert _fuzz(app, server, SLOW_EXAMPLES) > 0


def test_the_examples_of_the_document_succeed(served):
    """The documented examples (area messina, a stored minute, a report) answer 200 with the key."""
    _, server = served
    for path in ("/api/v1/areas/messina/minutes/2026-03-01T12:00:00Z", "/api/v1/areas/messina/reports",
                 "/api/v1/areas/messina/reports/2026-03/report.html", "/api/v1/areas/messina/daily?date=2026-03-01"):
        resp = requests.get(server.url(path), headers=AUTH, timeout=REQUEST_TIMEOUT_S)
        assert resp.status_code == 200, (path, resp.status_code, resp.text[:300])
