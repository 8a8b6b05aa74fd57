"""Which position noise σ an area uses is shown by the API (/areas) and by the report."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from service import reports
from service.api.app import create_app
from service.settings import load_settings
from service.store import Store
from tests.api_helpers import TestClient, simulated_minutes

START = datetime(2016, 2, 3, tzinfo=UTC)


def test_areas_and_the_report_say_which_sigma_each_area_uses(tmp_path):
    url = f"sqlite:///{tmp_path / 'deci.sqlite'}"
    settings = load_settings().with_overrides(
        store={"database_url": url, "data_dir": str(tmp_path)},
        engine={"position_noise_m": 10.0},
        areas=[{"name": "messina", "bbox": [15.45, 37.90, 15.80, 38.35], "timezone": "Europe/Rome"},
               {"name": "solent", "bbox": [-1.60, 50.50, -0.70, 50.95], "timezone": "Europe/London",
                "position_noise_m": 0.0}],
    )
    with Store.open(data_dir=tmp_path, database_url=url,
                    area_timezones={"messina": "Europe/Rome", "solent": "Europe/London"}) as store:
        store.write(simulated_minutes("messina", START, START + timedelta(hours=2), seed=3))
    with TestClient(create_app(settings), client=("127.0.0.1", 40000)) as client:
        items = {a["name"]: a for a in client.get("/api/v1/areas").json()}
    assert items["messina"]["position_noise_m"] == 10.0 and items["solent"]["position_noise_m"] == 0.0

    summary = reports.write_report(reports.data_from_store(settings, "messina", reports.Period.month("2016-02")),
                                   tmp_path / "out")
    assert summary["position_noise_m"] == 10.0
    assert "position noise σ: 10 m" in (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
