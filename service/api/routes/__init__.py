"""One module of routes per resource, each an ``APIRouter`` named ``router``."""

from fastapi import APIRouter

from service.api.schemas import ErrorOut

ERRORS: dict[int | str, dict] = {
    401: {"model": ErrorOut, "description": "missing or invalid API key (header WWW-Authenticate: Bearer)"},
    403: {"model": ErrorOut, "description": "no API key configured and the client is not on loopback"},
    404: {"model": ErrorOut, "description": "unknown area (or minute, or report file)"},
    422: {"model": ErrorOut, "description": "a parameter is invalid; details.parameter names it"},
}


def api_router() -> APIRouter:
    return APIRouter(responses=ERRORS)
