"""Every input the fuzzers once failed on (tests/fuzz/regressions/*.json) passes its target's checks."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fuzz.targets import load_case, replay

REGRESSIONS = sorted((Path(__file__).parent / "regressions").glob("*.json"))


def test_there_are_regression_cases_for_every_target() -> None:
    targets = {load_case(p.read_text(encoding="utf-8"))[0].name for p in REGRESSIONS}
    assert targets == {"nmea", "nmea_file", "csv", "parquet"}


@pytest.mark.parametrize("path", REGRESSIONS, ids=[p.stem for p in REGRESSIONS])
def test_regression_case_passes(path: Path, tmp_path: Path) -> None:
    _target, _case, meta = load_case(path.read_text(encoding="utf-8"))
    assert meta["note"], f"{path.name}: say what the input once broke"
    got = replay(path, tmp_path)
    expected = meta.get("outcome")
    if expected is not None:
        assert dict(got) == expected
