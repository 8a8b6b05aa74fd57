"""From snapshot rows to per-minute results: the one step live and batch share.

:func:`compute_minutes` takes a frame of ``ingest.schema.SNAPSHOT_COLUMNS``
rows (any number of areas and minutes), runs the batch engine once over all of
them and returns the ``minutes`` rows (one per area and minute) and the
``ships`` rows (the snapshot rows with ``k``, ``entropy`` and ``deci``).
The live worker calls it with one minute, the backfill with a month: both get
the numbers :func:`service.engine.compute_deci` gives for each snapshot.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ingest.groups import group_by_key
from ingest.schema import empty_frame
from ingest.units import MINUTE_MS
from service.engine import compute_deci_batch, ln_deci_array
from service.store.schema import MINUTE_INPUT_COLUMNS as MINUTE_COLUMNS
from service.store.schema import SHIP_COLUMNS as SHIP_RESULT_COLUMNS

MINUTE_NS = MINUTE_MS * 1_000_000


def compute_minutes(snapshots: pd.DataFrame, coord_modes: dict[str, str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """DECI of every (area, minute) snapshot in ``snapshots``.

    Parameters
    ----------
    snapshots : DataFrame
        Rows with the ``SNAPSHOT_COLUMNS``; rows sharing ``area`` and
        ``minute`` form one snapshot.
    coord_modes : dict
        Coordinate mode of each area, recorded with every result.

    Returns
    -------
    minutes : DataFrame
        ``MINUTE_COLUMNS``, one row per snapshot, sorted by area and minute.
        ``n_moving`` counts ships with ``radius_deg > 0``.
    ships : DataFrame
        The input rows with ``k``, ``entropy`` (nats) and ``deci`` added.
    """
    if snapshots.empty:
        return empty_frame(MINUTE_COLUMNS), empty_frame(SHIP_RESULT_COLUMNS)
    areas = snapshots["area"].astype(str)
    area_names, area_code = np.unique(areas.to_numpy(), return_inverse=True)
    minute_ns = pd.DatetimeIndex(snapshots["minute"]).tz_convert("UTC").as_unit("ns").asi8
    minute_no = minute_ns // MINUTE_NS
    keys = area_code.astype(np.int64) * (1 << 40) + minute_no
    res = compute_deci_batch(keys, snapshots["x_deg"].to_numpy(), snapshots["y_deg"].to_numpy(),
                             snapshots["radius_deg"].to_numpy())

    ships = snapshots.copy()
    ships["k"] = res.neighbours
    ships["entropy"] = res.entropy
    ships["deci"] = res.values

    moving = (snapshots["radius_deg"].to_numpy() > 0).astype(np.int64)
    order, starts, _ = group_by_key(keys)
    n_moving = np.add.reduceat(moving[order], starts)

    key_area = (res.keys >> 40).astype(np.int64)
    key_minute = (res.keys & ((1 << 40) - 1)) * MINUTE_NS
    names = area_names[key_area]
    minutes = pd.DataFrame(
        {
            "area": names.astype(object),
            "minute": pd.to_datetime(key_minute, unit="ns", utc=True),
            "deci": res.index,
            "ln_deci": ln_deci_array(res.index),
            "n_ships": res.n,
            "n_moving": n_moving.astype(np.int64),
            "coord_mode": [coord_modes.get(a, "degrees") for a in names],
        }
    )
    minutes = minutes.sort_values(["area", "minute"], kind="stable").reset_index(drop=True)
    return minutes.astype(MINUTE_COLUMNS), ships.astype(SHIP_RESULT_COLUMNS)
