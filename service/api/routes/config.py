"""``GET /api/v1/config``: the settings a client needs (never keys or store URLs)."""

from __future__ import annotations

from service.api.context import Ctx
from service.api.routes import api_router
from service.api.schemas import AreaContextConfigOut, ConfigOut, DashboardConfigOut, FeedConfigOut
from service.risk.context import ContextParams

router = api_router()


@router.get(
    "/config",
    response_model=ConfigOut,
    summary="Client settings",
    description="What the dashboard and scripts need to know: the base-map tile URL, the page sizes and how "
    "often the live feed looks at the store, and each area's context settings (baseline days, level thresholds). "
    "No secrets.",
    tags=["areas"],
)
async def client_config(ctx: Ctx) -> ConfigOut:
    api = ctx.settings.api
    return ConfigOut(
        dashboard=DashboardConfigOut(tile_url=ctx.settings.dashboard.tile_url),
        api=FeedConfigOut(default_page_size=api.default_page_size, max_page_size=api.max_page_size,
                          stream_poll_s=api.stream_poll_s, live_fresh_s=api.live_fresh_s,
                          max_range_days=api.max_range_days),
        context={a.name: AreaContextConfigOut(**vars(ContextParams.from_settings(ctx.settings, a.name)))
                 for a in ctx.settings.areas},
    )
