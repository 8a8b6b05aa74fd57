"""`deci serve` and `deci run` move the start-up's objects out of the garbage collector's reach before
serving, `deci ingest` before its worker reads (service.commands._common.freeze_startup_objects): a
full collection then walks only what was made since. Each case runs in a process of its own (the
freeze is for the life of a process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests import config_files

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    env.pop("DECI_CONFIG", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=120, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_frozen_objects_are_out_of_the_collectors_generations():
    seen = _run(textwrap.dedent("""
        import gc, json
        import pandas, pyarrow, service.api.app
        tracked = len(gc.get_objects())
        from service.commands._common import freeze_startup_objects
        moved = freeze_startup_objects()
        print(json.dumps({"tracked": tracked, "moved": moved, "left": len(gc.get_objects())}))
    """))
    assert seen["moved"] > 50_000  # the modules of numpy, pandas, pyarrow, FastAPI...
    assert seen["left"] < seen["tracked"] / 10


@pytest.mark.parametrize("command", ["serve", "run"])
def test_the_server_starts_serving_with_the_start_ups_objects_frozen(command, tmp_path):
    """The uvicorn server's run() is replaced by one that records the collector's state and returns."""
    cfg = config_files.write_config(tmp_path, [{"name": "messina", "bbox": config_files.MESSINA_BBOX,
                                                "timezone": "Europe/Rome"}])
    code = textwrap.dedent(f"""
        import gc, json
        import service.commands.serve as serve
        seen = {{}}
        class Server:
            def __init__(self, config, stop_feed):
                self.should_exit = False
            def run(self, sockets=None):
                seen["frozen"] = gc.get_freeze_count()
                seen["tracked"] = len(gc.get_objects())
        serve._make_server_class = lambda: Server
        from service.cli import main
        args = ["{command}", "--config", {str(cfg)!r}, "--host", "127.0.0.1", "--port", "0", "-q"]
        status = main(args)
        print(json.dumps({{"status": status, **seen}}))
    """)
    seen = _run(code)
    assert seen["frozen"] > 50_000
    assert seen["tracked"] < seen["frozen"]


def test_the_live_worker_reads_its_first_line_with_the_start_ups_objects_frozen(tmp_path):
    """`deci ingest` on a small file: LiveWorker.run records the collector's state when it starts."""
    from ingest.simulate import simulate

    cfg = config_files.write_config(tmp_path, [{"name": "messina", "bbox": config_files.MESSINA_BBOX,
                                                "timezone": "Europe/Rome"}])
    feed = tmp_path / "feed.nmea"
    feed.write_text("\n".join(line for _, line in simulate(config_files.MESSINA_BBOX, ships=5, seed=1,
                                                           start_ms=1_514_764_800_000, duration_s=180)) + "\n")
    code = textwrap.dedent(f"""
        import gc, json
        import service.live as live
        seen = {{}}
        run = live.LiveWorker.run
        def recording(self, *args, **kwargs):
            seen["frozen"] = gc.get_freeze_count()
            seen["tracked"] = len(gc.get_objects())
            return run(self, *args, **kwargs)
        live.LiveWorker.run = recording
        from service.cli import main
        status = main(["ingest", "--config", {str(cfg)!r}, "--source", {str(feed)!r}, "-q"])
        print(json.dumps({{"status": status, **seen}}))
    """)
    seen = _run(code)
    assert seen["status"] == 0
    assert seen["frozen"] > 50_000
    assert seen["tracked"] < seen["frozen"]
