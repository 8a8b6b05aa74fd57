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
