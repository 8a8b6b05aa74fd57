"""Shared fixtures: the real AIS corpora beside the project, the slow flag, version header."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_AIS = Path(os.environ.get("DECI_SHARED_AIS", PROJECT_ROOT.parent / "shared" / "data" / "ais"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-slow", action="store_true", default=False, help="also run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--run-slow"):
        return
    skip = pytest.mark.skip(reason="slow test: run with --run-slow (make test-all)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def pytest_report_header(config: pytest.Config) -> list[str]:
    import numpy
    import pyarrow
    import scipy

    return [
        f"sqlite {sqlite3.sqlite_version}, numpy {numpy.__version__}, scipy {scipy.__version__}, "
        f"pyarrow {pyarrow.__version__}",
        f"real AIS corpora: {SHARED_AIS if SHARED_AIS.is_dir() else 'absent (tests that need them skip)'}",
        f"engine kernels: {', '.join(_available_kernels())} (DECI_ENGINE__KERNEL picks the default)",
    ]


def _available_kernels() -> tuple[str, ...]:
    from service import engine

    return engine.available_kernels()


def ais_corpus(name: str) -> Path:
    """Folder of one real AIS corpus; skips the test with the reason when it is absent."""
    path = SHARED_AIS / name
    if not path.is_dir():
        pytest.skip(f"real AIS corpus {name!r} absent: expected at {path} (set DECI_SHARED_AIS)")
    return path


@pytest.fixture
def shared_ais():
    """Callable returning a corpus folder, e.g. ``shared_ais('gpsd') / 'expected.jsonl'``."""
    return ais_corpus


def _engine_kernels() -> list:
    return [
        pytest.param(name, marks=pytest.mark.skipif(name not in _available_kernels(),
                                                     reason=f"the {name} kernel is not installed"))
        for name in ("numpy", "numba")
    ]


@pytest.fixture(params=_engine_kernels())
def engine_kernel(request: pytest.FixtureRequest):
    """Run the test once per engine kernel (service.engine.use_kernel), restoring the default after."""
    from service import engine

    previous = engine.kernel_in_use()
    engine.use_kernel(request.param)
    try:
        yield request.param
    finally:
        engine.use_kernel(previous)
