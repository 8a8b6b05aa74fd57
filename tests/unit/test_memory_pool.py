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
# mimalloc reserves its arena as one anonymous mapping of 1 GiB (asking Arrow's mimalloc pool for its
# figures would start that pool): count such mappings
big = 0
for line in open("/proc/self/maps"):
    fields = line.split()
    lo, hi = (int(x, 16) for x in fields[0].split("-"))
    big += hi - lo >= 1 << 30 and len(fields) == 5
print(json.dumps({"default": pa.default_memory_pool().backend_name, "arenas_1gib": big}))
"""


def _run(code: str, env_extra: dict[str, str] | None = None) -> dict:
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), **(env_extra or {})}
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_parquet_allocates_nothing_from_mimalloc_after_limit_memory_growth():
    """Without it the wheels' default pool is mimalloc, and the Parquet writer and reader allocate
    from it even after ``pyarrow.set_memory_pool`` (mimalloc then maps its 1 GiB arena); with it, never."""
    code = "from service.commands._common import limit_memory_growth\nlimit_memory_growth()\n" + PARQUET_ROUND_TRIP
    seen = _run(code)
    assert seen["default"] == "system"
    assert seen["arenas_1gib"] == 0


def test_without_it_the_parquet_round_trip_maps_mimallocs_arena():
    """The control of the test above: the same round trip with the wheels' default pool."""
    seen = _run(PARQUET_ROUND_TRIP)
    if seen["default"] != "mimalloc":
        pytest.skip(f"this pyarrow's default pool is {seen['default']}: no mimalloc arena to look for")
    assert seen["arenas_1gib"] >= 1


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


MMAPPED_AGAIN = """
import ctypes, json
class MI2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MI2
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
{setup}
first = libc.malloc(300_000)
libc.free(first)  # glibc's default: the threshold rises to 300,000 bytes
before = libc.mallinfo2().hblks
second = libc.malloc(300_000)
print(json.dumps({{"mmapped_blocks": libc.mallinfo2().hblks - before}}))
libc.free(second)
"""


def test_the_server_keeps_large_blocks_mapped_after_one_is_freed():
    """glibc's dynamic threshold would serve the second 300 KB block from the heap; with the server's fixed
    threshold it is mapped again (and given back when freed)."""
    default = _run(MMAPPED_AGAIN.format(setup=""))
    fixed = _run(MMAPPED_AGAIN.format(
        setup="from service.commands._common import SERVER_MMAP_THRESHOLD, limit_memory_growth\n"
              "limit_memory_growth(mmap_threshold_bytes=SERVER_MMAP_THRESHOLD)"))
    assert default["mmapped_blocks"] == 0
    assert fixed["mmapped_blocks"] >= 1
