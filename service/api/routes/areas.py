"""``GET /api/v1/areas``: the configured areas and the span of their stored minutes."""

from __future__ import annotations

import json

from service.api.context import Ctx
from service.api.params import iso
from service.api.routes import api_router
from service.api.schemas import AreaOut, JSONBytes

router = api_router()


@router.get(
    "/areas",
    response_model=list[AreaOut],
    summary="Configured areas",
    description="Every configured sea area: name, time zone, coordinate mode, GeoJSON geometry, and the first "
    "and last stored minute (null when the store holds none).",
    tags=["areas"],
)
async def list_areas(ctx: Ctx) -> JSONBytes:
    def compute() -> bytes:
        spans = ctx.reader.stored_span([a.name for a in ctx.settings.areas])
        out = []
        for a in ctx.settings.areas:
            lo, hi = spans.get(a.name, (None, None))
            out.append(
                AreaOut(
                    name=a.name,
                    timezone=a.timezone,
                    coord_mode=ctx.settings.coord_mode_of(a),
                    position_noise_m=ctx.settings.position_noise_m_of(a),
                    geometry=ctx.geometries[a.name],
                    first_minute=iso(lo),
                    last_minute=iso(hi),
                ).model_dump()
            )
        return json.dumps(out, separators=(",", ":")).encode()

    return JSONBytes(await ctx.cache.get(("areas",), compute, stale_ok=True))
