"""Run every benchmark: ``python -m tests.benchmarks [NAME ...]`` (``make bench``).

Each ``bench_*.py`` module has ``main(argv) -> None`` that prints its figures:
throughput and the ratio against a baseline measured in the same process.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time

import tests.benchmarks as package


def main(argv: list[str]) -> int:
    wanted = set(argv)
    names = sorted(m.name for m in pkgutil.iter_modules(package.__path__) if m.name.startswith("bench_"))
    for name in names:
        short = name.removeprefix("bench_")
        if wanted and short not in wanted and name not in wanted:
            continue
        print(f"== {short} ==", flush=True)
        started = time.perf_counter()
        importlib.import_module(f"tests.benchmarks.{name}").main([])
        print(f"   ({time.perf_counter() - started:.1f} s)\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
