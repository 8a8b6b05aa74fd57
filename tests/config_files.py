"""Config files for tests that run the worker, the backfill or the CLI: one writer instead of a TOML text each."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

MESSINA_BBOX = [15.45, 37.90, 15.80, 38.35]
"""lon0, lat0, lon1, lat1 of the Strait of Messina (as config/default.toml)."""
MESSINA_NORTH_BBOX = [15.45, 38.10, 15.80, 38.35]
SOLENT_BBOX = [-1.60, 50.50, -0.70, 50.95]

MESSINA = {"name": "messina", "bbox": MESSINA_BBOX, "timezone": "Europe/Rome"}
SOLENT = {"name": "solent", "bbox": SOLENT_BBOX, "timezone": "Europe/London"}


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str | Path):
        return json.dumps(str(v))  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, Sequence):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def write_config(
    folder: Path,
    areas: Sequence[Mapping[str, Any]] = (MESSINA,),
    *,
    data_dir: Path | None = None,
    **sections: Mapping[str, Any],
) -> Path:
    """``folder/deci.toml``: SQLite and Parquet under ``data_dir`` (``folder/var``), ``areas``, other sections.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     text = write_config(Path(tmp), api={"live_fresh_s": 60}).read_text()
    >>> "[api]\\nlive_fresh_s = 60" in text and '[[areas]]\\nname = "messina"' in text
    True
    """
    folder.mkdir(parents=True, exist_ok=True)
    data = data_dir if data_dir is not None else folder / "var"
    store = {"data_dir": data, "database_url": f"sqlite:///{data / 'deci.sqlite'}", **sections.pop("store", {})}
    parts = [("store", store), *sections.items()]
    lines: list[str] = []
    for name, values in parts:
        lines.append(f"[{name}]")
        lines += [f"{k} = {_value(v)}" for k, v in values.items()]
        lines.append("")
    for area in areas:
        lines.append("[[areas]]")
        lines += [f"{k} = {_value(v)}" for k, v in area.items()]
        lines.append("")
    path = folder / "deci.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
