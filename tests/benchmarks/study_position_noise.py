"""The position-noise study of docs/position-noise.md: ``python -m tests.benchmarks.study_position_noise``.

On the real samples it computes, for ``σ`` = 0, 5, 10 and 25 m
(``engine.position_noise_m``, docs/method.md §11), each minute's ln DECI and
the share of its top ship, and ln DECI of nested boxes of the same California
traffic; it prints the tables of the doc and, with ``--plots``, writes its PNG
figures under ``docs/`` (needs matplotlib). The inputs are read with the
project's own decoders and snapshot builder, as ``deci backfill`` reads them,
with the shipped defaults (``snapshot.default_length_m = 50`` for the Solent
sample, which has no lengths).

This is not a benchmark (``make bench`` does not run it): its name does not
start with ``bench_``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ingest.areas import Area
from ingest.exports import iter_export
from ingest.nmea import NmeaDecoder, iter_lines
from ingest.schema import POSITION_COLUMNS, STATIC_COLUMNS, empty_frame
from ingest.snapshots import SnapshotParams, build_snapshots
from ingest.units import metres_to_degrees
from service.engine import compute_deci_batch, ln_deci_array
from service.settings import Settings
from tests.conftest import ais_corpus

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"

SIGMAS_M: tuple[float, ...] = (0.0, 5.0, 10.0, 25.0)
"""The position noise values of the study, metres."""

CALIFORNIA_BOX: tuple[float, float, float, float] = (-118.5, 33.5, -117.9, 33.9)
"""Los Angeles / Long Beach: the box of issue 14."""

NESTED_HALF_WIDTHS_DEG: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.6, 1.2, 2.25)
"""Half-widths of the nested square boxes around the California box's centre (0.3 is about that box;
2.25 takes in the whole shipped ``socal`` area's longitude span)."""

SOLENT_DEFAULT_LENGTH_M = 50.0
"""Length given to the Solent sample's ships, which report none (``snapshot.default_length_m``)."""


# --------------------------------------------------------------------------- inputs


def read_nmea(path: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Positions and statics of one NMEA log (receive-time prefixed), decoded with the shipped defaults."""
    defaults = Settings()
    decoder = NmeaDecoder(dedup_window_s=defaults.snapshot.dedup_window_s,
                          fragment_expiry_s=defaults.ingest.fragment_expiry_s, source=str(path))
    for line in iter_lines(path):
        decoder.feed(line)
    decoder.finish()
    return decoder.take_positions(), decoder.take_statics()


def read_csv_export(path: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Positions and statics of one CSV export (columns recognised by name), in time order."""
    parts = list(iter_export(path))
    pos = pd.concat([p.positions for p in parts], ignore_index=True) if parts else empty_frame(POSITION_COLUMNS)
    st = pd.concat([p.statics for p in parts], ignore_index=True) if parts else empty_frame(STATIC_COLUMNS)
    order = np.argsort(pos["time_ms"].to_numpy(dtype=np.int64), kind="stable")
    return pos.iloc[order].reset_index(drop=True), st


def california_snapshots(folder: Path, boxes: dict[str, Sequence[float]] | None = None) -> pd.DataFrame:
    """Snapshots of the simpleais log in ``folder`` (2016-01-10 23:29-23:36 UTC) in each named box.

    The default box is the issue's, named ``la``.
    """
    params = SnapshotParams()
    pos, st = read_nmea(folder / "sample.ais")
    boxes = boxes or {"la": CALIFORNIA_BOX}
    areas = [Area.from_bbox(name, list(b), timezone="America/Los_Angeles") for name, b in boxes.items()]
    return build_snapshots(pos, st, areas, params)


def solent_snapshots(folder: Path, default_length_m: float = SOLENT_DEFAULT_LENGTH_M) -> pd.DataFrame:
    """Snapshots of the Solent sample in ``folder`` (2016-01-12 13:02-14:26 UTC) in the shipped ``solent`` area."""
    params = SnapshotParams(default_length_m=default_length_m)
    pos, st = read_csv_export(folder / "SolentAIS_20160112_130211.csv")
    area = Area.from_geojson(ROOT / "config" / "areas" / "solent.geojson", name="solent", timezone="Europe/London")
    return build_snapshots(pos, st, [area], params)


# --------------------------------------------------------------------------- the figures


def per_minute(snaps: pd.DataFrame, sigma_m: float) -> pd.DataFrame:
    """ln DECI, ships, moving ships and the top ship's share of each (area, minute) at noise ``sigma_m``."""
    keys = pd.factorize(snaps["area"].astype(str) + "|" + snaps["minute"].astype(str))[0]
    res = compute_deci_batch(keys, snaps["x_deg"].to_numpy(), snaps["y_deg"].to_numpy(),
                             snaps["radius_deg"].to_numpy(), position_noise=float(metres_to_degrees(sigma_m)))
    frame = snaps[["area", "minute", "mmsi"]].copy()
    frame["key"] = keys
    frame["deci"] = res.values
    frame["k"] = res.neighbours
    frame["moving"] = snaps["radius_deg"].to_numpy() > 0
    ln_index = dict(zip(res.keys.tolist(), ln_deci_array(res.index).tolist(), strict=True))
    rows = []
    for (area, minute), g in frame.groupby(["area", "minute"], sort=True):
        total = math.fsum(g["deci"].tolist())
        top = int(np.argmax(g["deci"].to_numpy()))
        rows.append({
            "area": area, "minute": minute, "sigma_m": sigma_m, "n_ships": len(g), "n_moving": int(g["moving"].sum()),
            "ln_deci": ln_index[int(g["key"].iloc[0])], "top_share": g["deci"].iloc[top] / total if total > 0 else 0.0,
            "top_mmsi": int(g["mmsi"].iloc[top]), "top_k": int(g["k"].iloc[top]),
        })
    return pd.DataFrame(rows)


def sweep(snaps: pd.DataFrame, sigmas_m: Iterable[float] = SIGMAS_M) -> pd.DataFrame:
    """:func:`per_minute` for each ``σ``, stacked."""
    return pd.concat([per_minute(snaps, s) for s in sigmas_m], ignore_index=True)


def nested_boxes(half_widths_deg: Iterable[float] = NESTED_HALF_WIDTHS_DEG) -> dict[str, list[float]]:
    """Square boxes (in degrees) centred on the California box, named by their half-width."""
    lon0, lat0, lon1, lat1 = CALIFORNIA_BOX
    cx, cy = (lon0 + lon1) / 2, (lat0 + lat1) / 2
    return {f"w{w:g}": [cx - w, cy - w, cx + w, cy + w] for w in half_widths_deg}


# --------------------------------------------------------------------------- output

FOCUS_MINUTE = pd.Timestamp("2016-01-10 23:30", tz="UTC")
"""The minute of issue 14 (ln DECI 21.25, one ship carrying 99.9999 %)."""

COMPLETE_MINUTES = pd.date_range("2016-01-10 23:30", "2016-01-10 23:35", freq="min", tz="UTC")
"""The simpleais log's complete minutes (23:29 and 23:36 are partial)."""


def nested_table(nested: pd.DataFrame) -> pd.DataFrame:
    """Per box: ships, moving, ln DECI of 23:30 and the mean over the complete minutes, per ``σ``."""
    focus = nested[nested["minute"] == FOCUS_MINUTE]
    full = nested[nested["minute"].isin(COMPLETE_MINUTES)]
    zero = focus[focus["sigma_m"] == 0].set_index("half_width_deg")
    out = pd.DataFrame({
        "half-width (deg)": zero.index.to_numpy(),
        "ships 23:30": zero["n_ships"].to_numpy(),
        "moving": zero["n_moving"].to_numpy(),
        "top k (σ=0)": zero["top_k"].to_numpy(),
    })
    for sigma in sorted(nested["sigma_m"].unique()):
        at = focus[focus["sigma_m"] == sigma].set_index("half_width_deg")["ln_deci"]
        out[f"ln DECI 23:30, σ={sigma:g}"] = at.reindex(zero.index).to_numpy()
    for sigma in (0.0, max(nested["sigma_m"])):
        mean = full[full["sigma_m"] == sigma].groupby("half_width_deg")["ln_deci"].mean()
        out[f"mean 23:30-35, σ={sigma:g}"] = mean.reindex(zero.index).to_numpy()
    return out



def _summary(table: pd.DataFrame) -> pd.DataFrame:
    """Per ``σ``: ln DECI min/mean/max over the minutes and the top share's median and max."""
    g = table.groupby("sigma_m")
    return pd.DataFrame({
        "minutes": g.size(),
        "ln_deci_min": g["ln_deci"].min(), "ln_deci_mean": g["ln_deci"].mean(), "ln_deci_max": g["ln_deci"].max(),
        "top_share_median": g["top_share"].median(), "top_share_max": g["top_share"].max(),
    })


def _markdown(frame: pd.DataFrame, floatfmt: str = ".3f") -> str:
    cols = list(frame.columns)
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for row in frame.itertuples(index=False):
        cells = [format(v, floatfmt) if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _plots(cal: pd.DataFrame, sol: pd.DataFrame, nested: pd.DataFrame) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for ax, table, title in ((axes[0], cal, "California (simpleais, LA/Long Beach box)"),
                             (axes[1], sol, "Solent (default length 50 m)")):
        for sigma, g in table.groupby("sigma_m"):
            ax.plot(g["minute"].dt.strftime("%H:%M"), g["ln_deci"], marker="o", ms=3, label=f"σ = {sigma:g} m")
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("ln DECI")
        ax.tick_params(axis="x", labelrotation=90, labelsize=6)
        ticks = ax.get_xticks()
        ax.set_xticks(ticks[:: max(1, len(ticks) // 12)])
    axes[0].legend(fontsize=7)
    path = DOCS / "position-noise-ln-deci.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    fig, ax = plt.subplots(figsize=(5, 3.6), constrained_layout=True)
    for sigma, g in nested[nested["minute"].isin(COMPLETE_MINUTES)].groupby("sigma_m"):
        m = g.groupby("half_width_deg")["ln_deci"].mean()
        ax.plot(m.index, m.to_numpy(), marker="o", label=f"σ = {sigma:g} m")
    ax.set_xscale("log")
    ax.set_xlabel("half-width of the box (degrees)")
    ax.set_ylabel("mean ln DECI, 23:30-23:35 UTC")
    ax.set_title("Nested boxes, same California traffic", fontsize=9)
    ax.legend(fontsize=7)
    path = DOCS / "position-noise-extent.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.benchmarks.study_position_noise", description=__doc__)
    parser.add_argument("--plots", action="store_true", help="also write the PNG figures under docs/")
    args = parser.parse_args(list(argv))
    pd.set_option("display.width", 160)

    cal = sweep(california_snapshots(ais_corpus("simpleais")))
    sol = sweep(solent_snapshots(ais_corpus("stonesoup_solent")))
    boxes = nested_boxes()
    nested_snaps = california_snapshots(ais_corpus("simpleais"), boxes)
    nested = sweep(nested_snaps)
    nested["half_width_deg"] = nested["area"].str.removeprefix("w").astype(float)

    print("## California, box", list(CALIFORNIA_BOX), "\n")
    print(_markdown(_summary(cal).reset_index()), "\n")
    print("### per minute: ln DECI | top share (top ship's MMSI, k)\n")
    wide = cal.assign(cell=[f"{a:.2f} / {b:.6f} ({m}, k={k})" for a, b, m, k
                            in zip(cal["ln_deci"], cal["top_share"], cal["top_mmsi"], cal["top_k"], strict=True)])
    piv = wide.pivot(index="minute", columns="sigma_m", values="cell")
    counts = cal[cal["sigma_m"] == 0].set_index("minute")[["n_ships", "n_moving"]]
    piv = counts.join(piv).reset_index()
    piv["minute"] = piv["minute"].dt.strftime("%H:%M")
    piv.columns = ["minute (UTC)", "ships", "moving"] + [f"σ = {s:g} m" for s in SIGMAS_M]
    print(_markdown(piv), "\n")

    print("## Solent, default length 50 m\n")
    print(_markdown(_summary(sol).reset_index()), "\n")

    print("## Nested boxes around the California box's centre\n")
    print(_markdown(nested_table(nested), ".2f"), "\n")

    if args.plots:
        for path in _plots(cal, sol, nested):
            print("wrote", path.relative_to(ROOT))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
