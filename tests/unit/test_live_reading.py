"""The live worker's reading loop hands lines to its looks without a lock: each line keeps its receive time.

:meth:`service.live.LiveWorker.run` appends a line, then its receive time, to two queues; a look
(from the loop or from the idle thread) takes as many of each as there are times. A look that
comes between the two appends must leave the line for the next look, not pair it with another
line's time.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from ingest.simulate import position_sentence
from service.live import LiveWorker
from service.pipeline import Pipeline
from service.settings import load_settings
from tests import config_files

START_MS = 1_700_000_000_000  # a minute boundary (UTC)


def bare_line(mmsi: int) -> str:
    """A position report with no tag block: its time is the receive time given with it."""
    return position_sentence(msg_type=1, mmsi=mmsi, status=0, speed=10.0, lon=15.6, lat=38.2, course=90.0,
                             heading=90, second=0, accuracy=0, channel="A")


@pytest.fixture
def worker(tmp_path: Path) -> Iterator[LiveWorker]:
    settings = load_settings(config_files.write_config(tmp_path))
    w = LiveWorker(Pipeline.open(settings), "reading", publish=lambda area, row: None)
    yield w
    w.monitor.stop()
    w.pipeline.store.close()


def test_a_look_between_a_line_and_its_time_leaves_the_line_for_the_next_look(worker: LiveWorker) -> None:
    worker._read.append(bare_line(211000001))
    worker._read_ms.append(START_MS + 1_000)
    worker._read.append(bare_line(211000002))  # the reading loop is between the two appends
    worker._decode()
    assert list(worker._read) == [bare_line(211000002)] and not worker._read_ms
    worker._read_ms.append(START_MS + 2_000)
    worker._decode()
    assert not worker._read and not worker._read_ms
    pos = worker.decoder.take_positions()
    assert dict(zip(pos["mmsi"].tolist(), pos["time_ms"].tolist(), strict=True)) == {
        211000001: START_MS + 1_000, 211000002: START_MS + 2_000}
    assert worker.status.lines == 2


def test_run_with_idle_looks_keeps_every_line_with_its_time(worker: LiveWorker) -> None:
    """A source that pauses now and then: the idle thread looks during the pauses, the loop between."""
    n = 3_000
    expected = {211_000_000 + i: START_MS + 20 * i for i in range(n)}  # one report per ship, 20 ms apart

    def lines():
        for i, (mmsi, ms) in enumerate(expected.items()):
            yield bare_line(mmsi), ms
            if i % 500 == 499:
                time.sleep(0.3)  # longer than the idle thread's quiet time

    seen: dict[int, int] = {}
    threads: set[str] = set()
    take = worker.decoder.take_positions
    lock = threading.Lock()

    def taking():  # what each look takes from the decoder, recorded before the worker uses it
        pos = take()
        with lock:
            seen.update(zip(pos["mmsi"].tolist(), pos["time_ms"].tolist(), strict=True))
            threads.add(threading.current_thread().name)
        return pos

    worker.decoder.take_positions = taking  # type: ignore[method-assign]
    status = worker.run(lines())
    assert status.lines == n
    assert seen == expected
    assert "deci-live-idle" in threads  # the idle thread looked during a pause
