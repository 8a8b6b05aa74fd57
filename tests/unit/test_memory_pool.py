"""The long-running commands take every Arrow buffer from the system allocator (see
:func:`service.commands._common.limit_memory_growth`): Arrow's C++ default pool is chosen once,
when pyarrow loads, so the commands must set it before anything imports pyarrow."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PARQUET_ROUND_TRIP = """
import io, json
import numpy as np, pyarrow as pa, pyarrow.parquet as pq
table = pa.table({"minute": np.arange(200_000, dtype=np.int64), "lat": np.linspace(38.0, 38.4, 200_000)})
buf = io.BytesIO()
pq.write_table(table, buf, compression="zstd")
assert pq.read_table(io.BytesIO(buf.getvalue())).num_rows == 200_000
print(json.dumps({"default": pa.default_memory_pool().backend_name,
                  "mimalloc_peak": pa.mimalloc_memory_pool().max_memory()}))
"""


def _run(code: str, env_extra: dict[str, str] | None = None) -> dict:
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), **(env_extra or {})}
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_parquet_allocates_nothing_from_mimalloc_after_limit_memory_growth():
    """Without it the wheels' default pool is mimalloc, and the Parquet writer and reader allocate
    from it even after ``pyarrow.set_memory_pool``; with it, not one byte."""
    code = "from service.commands._common import limit_memory_growth\nlimit_memory_growth()\n" + PARQUET_ROUND_TRIP
    seen = _run(code)
    assert seen["default"] == "system"
    assert seen["mimalloc_peak"] == 0


def test_a_pool_the_user_chose_is_kept():
    code = "from service.commands._common import limit_memory_growth\nlimit_memory_growth()\n" + PARQUET_ROUND_TRIP
    assert _run(code, {"ARROW_DEFAULT_MEMORY_POOL": "jemalloc"})["default"] == "jemalloc"


@pytest.mark.parametrize("command", ["ingest", "run", "serve"])
def test_commands_limit_memory_before_pyarrow_loads(command, tmp_path):
    """Each long-running command calls limit_memory_growth before pyarrow is imported (here the
    command then stops at its missing config file)."""
    code = textwrap.dedent(f"""
        import json, sys
        import service.commands._common as common
        import service.commands.{command} as cmd
        seen = []
        def spy(*args, **kwargs):
            seen.append("pyarrow" in sys.modules)
            return common.limit_memory_growth(*args, **kwargs)
        cmd.limit_memory_growth = spy
        from service.cli import main
        status = main(["{command}", "--config", {str(tmp_path / "missing.toml")!r}]
                      + (["--source", "sim://x"] if "{command}" == "ingest" else []))
        print(json.dumps({{"status": status, "pyarrow_loaded_before": seen}}))
    """)
    seen = _run(code)
    assert seen["status"] != 0  # the missing config file
    assert seen["pyarrow_loaded_before"] == [False]
