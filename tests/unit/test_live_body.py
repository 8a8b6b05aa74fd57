"""``/live``'s body is encoded once per newest row and risk; each request writes only its ``age_s``."""

from __future__ import annotations

import json

from service.api.routes.minutes import _live_body


def _out(age_s: float, area: str = "messina") -> dict:
    return {"area": area, "minute": "2026-03-01T12:00:00+00:00", "deci": 0.25, "ln_deci": -1.3862943611198906,
            "n_ships": 3, "n_moving": 2, "n_no_length": 0, "n_no_interval": 1, "coord_mode": "degrees",
            "age_s": age_s}


RISK = {"context": {"percentile": 97.5, "level": "high", "trend": "rising"},
        "top": [{"mmsi": 247000111, "share": 0.93, "neighbours": [247000222, 247000333]}],
        "explanation": "93 % of this minute's DECI comes from 1 ship"}


def whole(out: dict, risk: dict) -> bytes:
    return json.dumps({**out, **risk}, separators=(",", ":")).encode()


def test_each_request_gets_the_bytes_of_the_whole_object_with_its_own_age():
    kept: dict = {}
    row = {"minute": "a row"}
    for age in (0.0, 12.5, 3.125, 59.999, 1e-3, 86400.0):
        body = _live_body(kept, "messina", row, RISK, _out(age))
        assert body == whole(_out(age), RISK)
        assert json.loads(body)["age_s"] == age
    assert len(kept) == 1 and kept["messina"][0] is row


def test_a_new_row_or_risk_is_encoded_again():
    kept: dict = {}
    row = {"minute": "a row"}
    _live_body(kept, "messina", row, RISK, _out(1.0))
    other_risk = {**RISK, "explanation": "no ship carries most of it"}
    assert _live_body(kept, "messina", row, other_risk, _out(2.0)) == whole(_out(2.0), other_risk)
    new_row = {"minute": "a row"}  # equal, but another read of the store
    out = {**_out(3.0), "deci": 0.5}
    assert _live_body(kept, "messina", new_row, other_risk, out) == whole(out, other_risk)
    assert kept["messina"][0] is new_row and kept["messina"][1] is other_risk


def test_areas_are_kept_apart():
    kept: dict = {}
    a, b = {"minute": "a"}, {"minute": "b"}
    _live_body(kept, "messina", a, RISK, _out(1.0))
    assert _live_body(kept, "solent", b, RISK, _out(2.0, "solent")) == whole(_out(2.0, "solent"), RISK)
    assert _live_body(kept, "messina", a, RISK, _out(4.0)) == whole(_out(4.0), RISK)


def test_a_value_holding_the_mark_falls_back_to_the_whole_encoding():
    kept: dict = {}
    risk = {**RISK, "explanation": "\x00age_s\x00"}
    for age in (1.0, 2.0):
        assert _live_body(kept, "messina", {"minute": "m"}, risk, _out(age)) == whole(_out(age), risk)


# --------------------------------------------------------------------------- while a new minute is read


def test_while_one_request_reads_a_new_minute_the_others_get_the_minute_before(tmp_path):
    """A real server: minute 12:00 is served, 12:01 is stored; the first request after it waits for
    12:01's risk (held here), a request meanwhile answers 12:00 at once with its age brought up to date,
    and once the first is done every request answers 12:01."""
    import threading
    import time
    from datetime import UTC, datetime

    import httpx
    import pandas as pd

    from service.api.app import create_app
    from service.settings import load_settings
    from service.store import Store
    from tests.api_helpers import Served, simulated_minutes
    from tests.config_files import MESSINA_BBOX

    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    rows = simulated_minutes("messina", datetime(2026, 3, 1, 11, 0, tzinfo=UTC), datetime(2026, 3, 1, 12, 2,
                             tzinfo=UTC), keep_fraction=1.0, zero_fraction=0.0)
    first, second = rows.iloc[:-1], rows.iloc[-1:]
    assert second["minute"].iloc[0] == pd.Timestamp("2026-03-01T12:01:00Z")
    store = Store.open(data_dir=tmp_path, database_url=url, area_timezones={"messina": "Europe/Rome"})
    store.write(first)
    settings = load_settings().with_overrides(
        store={"database_url": url, "data_dir": str(tmp_path)}, api={"stream_poll_s": 0.01},
        areas=[{"name": "messina", "bbox": MESSINA_BBOX, "timezone": "Europe/Rome"}])
    app = create_app(settings)
    views = app.state.deci.risk
    entered, release = threading.Event(), threading.Event()
    real_summary = views.summary

    def held_summary(area, minute, ln_deci, n_ships):
        if minute == pd.Timestamp("2026-03-01T12:01:00Z"):
            entered.set()
            assert release.wait(20)
        return real_summary(area, minute, ln_deci, n_ships)

    views.summary = held_summary
    answers: list[dict] = []
    with Served(app) as served, httpx.Client(base_url=served.base, timeout=20) as client:
        before = client.get("/api/v1/areas/messina/live").json()
        assert before["minute"] == "2026-03-01T12:00:00+00:00"
        store.write(second)
        store.close()
        time.sleep(0.05)  # past api.stream_poll_s: the server sees the new version
        waiting = threading.Thread(target=lambda: answers.append(client.get("/api/v1/areas/messina/live").json()))
        waiting.start()
        assert entered.wait(20)
        with httpx.Client(base_url=served.base, timeout=20) as other:
            meanwhile = other.get("/api/v1/areas/messina/live").json()
        assert not answers  # the first is still held
        release.set()
        waiting.join(20)
        after = client.get("/api/v1/areas/messina/live").json()
    assert meanwhile["minute"] == before["minute"]
    assert {k: v for k, v in meanwhile.items() if k != "age_s"} == {k: v for k, v in before.items() if k != "age_s"}
    assert meanwhile["age_s"] > before["age_s"]
    assert answers[0]["minute"] == after["minute"] == "2026-03-01T12:01:00+00:00"
    assert answers[0]["deci"] == float(second["deci"].iloc[0])
