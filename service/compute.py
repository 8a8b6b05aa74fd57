"""From snapshot rows to per-minute results: the one step live and batch share.

:func:`compute_minutes` takes a frame of ``ingest.schema.SNAPSHOT_COLUMNS``
rows (any number of areas and minutes), runs the batch engine once over all of
them and returns the ``minutes`` rows (one per area and minute) and the
``ships`` rows (the snapshot rows with ``k``, ``entropy`` and ``deci``).
The live worker calls it with one minute, the backfill with a month: both get
the numbers :func:`service.engine.compute_deci` gives for each snapshot.

Data quality of each minute (stored beside ``n_ships`` and ``n_moving``):
``n_no_length`` counts the ships whose length is unknown after
``snapshot.default_length_m`` was applied (no static report with dimensions,
no length column, and no default), ``n_no_interval`` those with no report
interval (fewer than two reports in the interval window). Either makes the
ship's search radius 0 (docs/method.md §4-5): it still counts in ``n_ships``
and as a neighbour, but never has neighbours of its own. :class:`LengthCoverage`
sums, over a run, the ships moving at a speed the radius uses (SOG > 0) and
how many of them have no length; :meth:`LengthCoverage.warning` is the one
message the backfill, the live worker and ``/readyz`` give when more than
:data:`NO_LENGTH_WARN_SHARE` of them have none.

An area's optional position noise (``engine.position_noise_m`` or its own
``position_noise_m``, docs/method.md §11) reaches the engine as a standard
deviation in engine coordinates: :func:`position_noise_deg` converts the
settings, :func:`compute_minutes` takes the result.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ingest.groups import group_by_key
from ingest.schema import empty_frame, with_dtypes
from ingest.units import MINUTE_MS, metres_to_degrees
from service.engine import compute_deci_batch, ln_deci_array
from service.store.schema import MINUTE_INPUT_COLUMNS as MINUTE_COLUMNS
from service.store.schema import SHIP_COLUMNS as SHIP_RESULT_COLUMNS

if TYPE_CHECKING:
    from service.settings import Settings

MINUTE_NS = MINUTE_MS * 1_000_000

NO_LENGTH_WARN_SHARE = 0.2
"""Warn when more than this share of a run's moving-speed ship-minutes have no length."""


def _unknown(values: np.ndarray) -> np.ndarray:
    """Where a length or an interval is unknown for the radius: NaN, or not positive (docs/method.md §4-5)."""
    with np.errstate(invalid="ignore"):
        return ~(np.isfinite(values) & (values > 0))


@dataclass
class LengthCoverage:
    """Ship-minutes moving at a speed the radius uses (SOG > 0), and how many have no length.

    Summed over a run (:meth:`add` each ``ships`` frame of :func:`compute_minutes`).

    Examples
    --------
    >>> c = LengthCoverage()
    >>> c.add(pd.DataFrame({"sog_knots": [0.0, 5.0, 7.0, float("nan")], "length_m": [float("nan")] * 4}))
    >>> c.moving, c.moving_no_length, c.share_no_length, c.warn
    (2, 2, 1.0, True)
    """

    moving: int = 0
    moving_no_length: int = 0

    def add(self, ships: pd.DataFrame) -> None:
        """Count the rows of a ``ships`` (or snapshot) frame: ``sog_knots`` and ``length_m``."""
        if ships.empty:
            return
        sog = ships["sog_knots"].to_numpy(dtype=np.float64)
        with np.errstate(invalid="ignore"):
            moving = np.isfinite(sog) & (sog > 0)
        self.moving += int(np.count_nonzero(moving))
        self.moving_no_length += int(np.count_nonzero(moving & _unknown(ships["length_m"].to_numpy(dtype=np.float64))))

    @property
    def share_no_length(self) -> float | None:
        """``moving_no_length / moving`` (None before any moving ship)."""
        return self.moving_no_length / self.moving if self.moving else None

    @property
    def warn(self) -> bool:
        """More than :data:`NO_LENGTH_WARN_SHARE` of the moving ship-minutes have no length."""
        share = self.share_no_length
        return share is not None and share > NO_LENGTH_WARN_SHARE

    def as_dict(self) -> dict[str, float | int | None]:
        share = self.share_no_length
        return {"moving_ship_minutes": self.moving, "moving_no_length": self.moving_no_length,
                "share_no_length": None if share is None else round(share, 4)}

    def warning(self, what: str = "this run") -> str | None:
        """The message to give when :attr:`warn` (None otherwise): what it means and the two fixes."""
        if not self.warn:
            return None
        share = self.share_no_length or 0.0
        return (
            f"{what}: {self.moving_no_length} of {self.moving} ship-minutes moving at SOG > 0 "
            f"({100 * share:.0f} %) have no ship length, so their search radius is 0 and they add nothing "
            "to DECI (the stored minutes undercount; see n_no_length). Fix: feed static data (AIS type 5/24 "
            "messages, or a length column in the export), or set snapshot.default_length_m "
            "(e.g. DECI_SNAPSHOT__DEFAULT_LENGTH_M=50) to give such ships an assumed length"
        )


def position_noise_deg(settings: Settings, area_names: Iterable[str] | None = None) -> dict[str, float]:
    """Each configured area's position noise ``σ`` in engine coordinates, for :func:`compute_minutes`.

    ``σ`` is the area's ``position_noise_m``, else ``engine.position_noise_m``
    (metres), converted like every length (``deg(σ)`` on the sphere of
    ``engine.earth_radius_m``, docs/method.md §3). Both coordinate modes give
    degrees of arc: ``degrees`` takes lon/lat as they are, ``local`` expresses
    the azimuthal equidistant metres with the same ``deg()``.

    Parameters
    ----------
    settings : Settings
    area_names : iterable of str, optional
        Only these areas (default: every configured area).

    Returns
    -------
    dict
        Area name to ``σ`` in degrees (0.0 where the noise is off).

    Examples
    --------
    >>> from service.settings import Settings
    >>> s = Settings.model_validate({"engine": {"position_noise_m": 10.0},
    ...     "areas": [{"name": "a", "bbox": [0, 0, 1, 1]},
    ...               {"name": "b", "bbox": [0, 0, 1, 1], "position_noise_m": 0.0}]})
    >>> {k: round(v * 111_194.92664455873, 9) for k, v in position_noise_deg(s).items()}
    {'a': 10.0, 'b': 0.0}
    """
    wanted = None if area_names is None else set(area_names)
    radius_m = settings.engine.earth_radius_m
    return {
        a.name: float(metres_to_degrees(settings.position_noise_m_of(a), earth_radius_m=radius_m))
        for a in settings.areas
        if wanted is None or a.name in wanted
    }


def compute_minutes(
    snapshots: pd.DataFrame, coord_modes: dict[str, str], *, position_noise_deg: Mapping[str, float] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """DECI of every (area, minute) snapshot in ``snapshots``.

    Parameters
    ----------
    snapshots : DataFrame
        Rows with the ``SNAPSHOT_COLUMNS``; rows sharing ``area`` and
        ``minute`` form one snapshot.
    coord_modes : dict
        Coordinate mode of each area, recorded with every result.
    position_noise_deg : mapping, optional
        Area name to position noise ``σ`` in engine coordinates (the unit of
        ``x_deg``; see :func:`position_noise_deg`), added as ``σ² I`` to
        every neighbourhood's covariance (docs/method.md §11). Areas not in
        it, and the default ``None``, use 0: the thesis's index.

    Returns
    -------
    minutes : DataFrame
        ``MINUTE_COLUMNS``, one row per snapshot, sorted by area and minute.
        ``n_moving`` counts ships with ``radius_deg > 0``, ``n_no_length``
        those whose ``length_m`` is unknown (NaN or not positive: no static,
        no default) and ``n_no_interval`` those whose ``interval_s`` is.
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
    noise = 0.0 if not position_noise_deg else _per_row(area_names, area_code, position_noise_deg)
    res = compute_deci_batch(keys, snapshots["x_deg"].to_numpy(), snapshots["y_deg"].to_numpy(),
                             snapshots["radius_deg"].to_numpy(), position_noise=noise)

    ships = snapshots.copy()
    ships["k"] = res.neighbours
    ships["entropy"] = res.entropy
    ships["deci"] = res.values

    moving = (snapshots["radius_deg"].to_numpy() > 0).astype(np.int64)
    no_length = _unknown(snapshots["length_m"].to_numpy(dtype=np.float64)).astype(np.int64)
    no_interval = _unknown(snapshots["interval_s"].to_numpy(dtype=np.float64)).astype(np.int64)
    order, starts, _ = group_by_key(keys)
    n_moving = np.add.reduceat(moving[order], starts)
    n_no_length = np.add.reduceat(no_length[order], starts)
    n_no_interval = np.add.reduceat(no_interval[order], starts)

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
            "n_no_length": n_no_length.astype(np.int64),
            "n_no_interval": n_no_interval.astype(np.int64),
            "coord_mode": [coord_modes.get(a, "degrees") for a in names],
        }
    )
    minutes = minutes.sort_values(["area", "minute"], kind="stable").reset_index(drop=True)
    return with_dtypes(minutes, MINUTE_COLUMNS), with_dtypes(ships, SHIP_RESULT_COLUMNS)


def _per_row(area_names: np.ndarray, area_code: np.ndarray, sigma: Mapping[str, float]) -> np.ndarray:
    """Each row's ``σ``: its area's value in ``sigma`` (0 when absent)."""
    per_area = np.array([float(sigma.get(str(a), 0.0)) for a in area_names], dtype=np.float64)
    return per_area[area_code]
