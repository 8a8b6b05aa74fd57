"""Large cached bodies, gzip-compressed once: ``Content-Encoding: gzip`` for the clients that accept it.

A minute's snapshot lists, for each ship, the MMSIs inside its search radius
(docs/method.md §10), so its JSON grows as the square of the ships: some 3 MB
for 540 ships whose radii span the area. Those lists repeat from ship to ship
and compress about 30-fold (to some 100 kB, 16 ms at zlib's level 6, which
runs without the GIL). Compressing per request, as a middleware would, costs
that much at every request; here a body is compressed when it is built, kept
with it in the result cache (:func:`with_gzip`), and each request picks its
variant from ``Accept-Encoding`` (:func:`accepts_gzip`, RFC 9110 §12.5.3).
Every answer of such a route carries ``Vary: Accept-Encoding``, so a shared
cache keeps the two apart.
"""

from __future__ import annotations

import gzip

from service.api.schemas import JSONBytes

GZIP_MIN_BYTES = 16 * 1024
"""Bodies below this size are sent as they are (their gzip would save little, at a cost per body)."""
GZIP_LEVEL = 6
"""zlib's default level: 3.1 MB of snapshot to 99 kB in 16 ms (level 1: 228 kB in 8 ms)."""
VARY = {"Vary": "Accept-Encoding"}

Variants = tuple[bytes, bytes]
"""``(body, gzip of body)``; the second is empty when the body is not worth compressing."""


def with_gzip(body: bytes) -> Variants:
    """``body`` and its gzip (empty below :data:`GZIP_MIN_BYTES`); the gzip has no time stamp, so it is
    the same bytes every time."""
    return body, (gzip.compress(body, compresslevel=GZIP_LEVEL, mtime=0) if len(body) >= GZIP_MIN_BYTES else b"")


def accepts_gzip(accept_encoding: str | None) -> bool:
    """Whether an ``Accept-Encoding`` header value accepts ``gzip``.

    ``gzip`` (or its alias ``x-gzip``) with a q-value above 0 accepts it;
    ``*`` above 0 accepts it unless ``gzip`` is listed itself; ``gzip;q=0``
    refuses it. A q-value that is not a number counts as 0.

    >>> accepts_gzip("gzip, deflate, br")
    True
    >>> accepts_gzip("br;q=1.0, gzip;q=0")
    False
    >>> accepts_gzip("*;q=0.5")
    True
    >>> accepts_gzip(None)
    False
    """
    if not accept_encoding:
        return False
    star: bool | None = None
    for item in accept_encoding.split(","):
        coding, *params = (part.strip() for part in item.split(";"))
        q = 1.0
        for param in params:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        coding = coding.lower()
        if coding in ("gzip", "x-gzip"):
            return q > 0
        if coding == "*":
            star = q > 0
    return bool(star)


def variant_response(variants: Variants, accept_encoding: str | None) -> JSONBytes:
    """The JSON answer of a cached body: its gzip when there is one and the client accepts it."""
    body, zipped = variants
    if zipped and accepts_gzip(accept_encoding):
        return JSONBytes(zipped, headers={**VARY, "Content-Encoding": "gzip"})
    return JSONBytes(body, headers=VARY)
