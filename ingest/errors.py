"""The one exception tree of the project, shared by every layer.

It lives at the bottom of the import graph (``ingest`` imports nothing from
``service``) so that every module can raise from it, and so it names the
failures of every layer, the store's (:class:`StoreError`, raised only in
``service``) included.

::

    DeciError                  base of every error we raise on purpose
    ├── InputError             bad data or arguments given to a function (also a ValueError)
    ├── ConfigError            a setting is unknown, mistyped or inconsistent
    ├── SourceError            a feed or file cannot be opened or read
    ├── StoreError             the store cannot be written or read (disk full, read-only, locked, corrupt file)
    └── NotFound               a named thing (area, minute, ...) does not exist

Each class carries the HTTP status and the error code the API answers with
(``status``, ``code``): plain class attributes, used only by ``service.api``,
which maps the tree onto its single JSON error shape. Nothing outside the API
raises HTTP errors.
"""

from __future__ import annotations


class DeciError(Exception):
    """Base of every error the project raises on purpose."""

    status: int = 500
    code: str = "internal_error"

    def __init__(self, message: str, *, details: dict | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.details = details or {}


class InputError(DeciError, ValueError):
    """Bad data or arguments: the message names the parameter and the fix."""

    status = 422
    code = "invalid_input"


class ConfigError(DeciError):
    """A setting is unknown, mistyped or inconsistent."""

    status = 500
    code = "config_error"


class SourceError(DeciError):
    """A feed or file cannot be opened or read."""

    status = 503
    code = "source_error"


class StoreError(DeciError):
    """The store cannot be written or read; ``kind`` says why, the message how to fix it.

    Kinds: ``disk_full``, ``read_only``, ``permission``, ``locked``, ``io_error``,
    ``unreachable``, ``missing``, ``corrupt_parquet``, ``corrupt_database``, ``error`` (anything else).
    ``details["kind"]`` repeats it for the API's error shape.
    """

    status = 503
    code = "store_unavailable"

    def __init__(self, message: str, *, kind: str = "error", details: dict | None = None) -> None:
        super().__init__(message, details={"kind": kind, **(details or {})})
        self.kind = kind


class NotFound(DeciError):
    """A named thing does not exist."""

    status = 404
    code = "not_found"
