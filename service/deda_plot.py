"""The PNG of ``deci deda --png``: the test cloud coloured by ``q_i`` from three views (thesis Fig. 4, 6)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

VIEWS = (("top (x-y)", 0, 1, 2), ("front (x-z)", 0, 2, 1), ("side (y-z)", 1, 2, 0))
"""Title, horizontal axis, vertical axis and depth axis (drawn far to near) of each view."""


def colour_limit(q: FloatArray) -> float:
    """Symmetric colour limit: the 99th percentile of ``|q|`` (outliers saturate), never 0."""
    if q.size == 0:
        return 1.0
    limit = float(np.quantile(np.abs(q), 0.99))
    return limit if limit > 0 else max(float(np.max(np.abs(q))), 1e-12)


def q_colours(q: FloatArray) -> npt.NDArray[np.uint8]:
    """RGB (uint8, shape (n, 3)) of ``q`` on the diverging map the PNG uses (0 = white)."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    limit = colour_limit(q)
    rgba = colormaps["coolwarm"](Normalize(-limit, limit)(q))
    return np.round(np.asarray(rgba)[:, :3] * 255).astype(np.uint8)


def draw(path: str | Path, points: FloatArray, q: FloatArray, *, title: str, unit: str = "mm") -> None:
    """Three orthographic views of ``points`` coloured by ``q`` with one colour bar, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    limit = colour_limit(q)
    norm = Normalize(-limit, limit)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), layout="constrained")
    size = float(np.clip(2e4 / max(points.shape[0], 1), 0.05, 4.0))
    mappable = None
    for ax, (name, h, v, depth) in zip(axes, VIEWS, strict=True):
        order = np.argsort(points[:, depth], kind="stable")  # painter's order: far first
        mappable = ax.scatter(points[order, h], points[order, v], c=q[order], s=size, cmap="coolwarm",
                              norm=norm, linewidths=0, rasterized=True)
        ax.set_title(name)
        ax.set_xlabel(f"{'xyz'[h]} ({unit})")
        ax.set_ylabel(f"{'xyz'[v]} ({unit})")
        ax.set_aspect("equal", adjustable="datalim")
    assert mappable is not None
    fig.colorbar(mappable, ax=list(axes), label="q_i (nats)", shrink=0.85)
    fig.suptitle(title)
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
