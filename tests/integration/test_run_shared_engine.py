"""`deci run` in this process: its live worker and its API read and write through one engine (one pool).

The command runs as a user starts it (``service.cli.main``), on the main thread, with a real
uvicorn server on loopback; a helper thread waits for the first live minute (so the worker's
store and the API's reader are both open), looks at the engines alive in the process, and
stops the command with SIGINT, as Ctrl-C does.
"""

from __future__ import annotations

import gc
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import Engine

from service.cli import main as cli_main
from service.store.engines import shared_engines
from tests.api_helpers import free_port
from tests.config_files import write_config


def _engines_on(url: str) -> list[Engine]:
    """Every SQLAlchemy engine alive in the process whose URL is ``url`` (found by the garbage collector).

    ``deci run`` freezes the objects alive when it starts serving (``gc.freeze``), and the collector's
    list leaves frozen objects out: they are unfrozen first (back into its oldest generation)."""
    gc.unfreeze()
    gc.collect()
    return [o for o in gc.get_objects() if isinstance(o, Engine) and str(o.url) == url]


def test_deci_run_gives_its_worker_and_its_api_one_engine_on_the_database(tmp_path: Path) -> None:
    port = free_port()
    cfg = write_config(tmp_path, simulate={"ships": 20})
    url = f"sqlite:///{tmp_path / 'var' / 'deci.sqlite'}"
    seen: dict[str, Any] = {}

    def look_then_stop() -> None:
        try:
            deadline = time.monotonic() + 90
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
                while time.monotonic() < deadline:
                    try:
                        r = client.get("/api/v1/areas/messina/live")
                    except httpx.TransportError:
                        r = None
                    if r is not None and r.status_code == 200:
                        seen["live"] = r.json()
                        break
                    time.sleep(0.3)
                if "live" in seen:
                    seen["shared"] = shared_engines().get(url)
                    seen["engines"] = len(_engines_on(url))
                    seen["readyz_store"] = client.get("/readyz").json().get("details", {}).get("store", "ok")
        finally:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C: uvicorn stops, then the worker

    helper = threading.Thread(target=look_then_stop, name="look-then-stop", daemon=True)
    helper.start()
    code = cli_main(["run", "--config", str(cfg), "--warmup", "5", "--port", str(port)])
    helper.join(timeout=30)

    assert code == 130  # interrupted, after a clean shutdown (as the shell reports Ctrl-C)
    assert "live" in seen, "no live minute within 90 s"
    assert seen["live"]["n_ships"] > 0
    # one engine on the database, used by two holders: the worker's store and the API's reader
    assert seen["shared"] == [2]
    assert seen["engines"] == 1
    assert seen["readyz_store"] == "ok"
    # both gave it back on the way out: its pool is closed and forgotten
    assert url not in shared_engines()
