"""Access control and request limits, as one ASGI middleware in front of every route.

* API keys: ``api.api_keys`` holds SHA-256 hex digests of bearer tokens. A
  request sends ``Authorization: Bearer <token>`` (browsers' ``EventSource``
  and ``WebSocket`` cannot set headers: they may send ``?access_token=<token>``
  instead). The token's digest is compared with every configured digest by
  :func:`hmac.compare_digest`. Missing or unknown -> 401 with
  ``WWW-Authenticate: Bearer``.
* No key configured: open access for loopback clients only (127.0.0.0/8,
  ::1); any other client gets 403. Behind a reverse proxy on the same host
  every client looks local: configure keys there.
* Protected: everything under ``/api/``, ``/readyz``, ``/metrics`` and the
  OpenAPI pages (``/docs``, ``/redoc``, ``/openapi.json``). Open:
  ``/healthz`` and the dashboard's static files.
* Request bodies over ``api.max_request_bytes`` -> 413, by
  ``Content-Length``, or by reading a chunked body up front.
* Logs never carry a token: :class:`RedactTokens` (installed on uvicorn's
  loggers by :func:`install_log_redaction`) replaces the value of every
  ``access_token=`` in a log line by ``***`` (uvicorn's access log and its
  WebSocket lines print the query string).
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import ipaddress
import logging
import re
from collections.abc import Iterable
from urllib.parse import parse_qs

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.errors import PayloadTooLarge, error_bytes

log = logging.getLogger(__name__)

PROTECTED_PREFIXES = ("/api/", "/readyz", "/metrics", "/docs", "/redoc", "/openapi.json")


TOKEN_PARAM = re.compile(r"(access_token=)[^&\s\"']*", re.IGNORECASE)
REDACTED_LOGGERS = ("uvicorn.access", "uvicorn.error", "uvicorn")


def redact_tokens(text: str) -> str:
    """``text`` with the value of every ``access_token=`` query parameter replaced by ``***``."""
    return TOKEN_PARAM.sub(r"\1***", text)


class RedactTokens(logging.Filter):
    """A log filter that takes ``access_token`` values out of a record's message and arguments.

    The arguments are redacted one by one (not merged into the message):
    uvicorn's access formatter reads them as a tuple.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and "access_token=" in record.msg.lower():
            record.msg = redact_tokens(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redact_arg(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redact_arg(v) for k, v in record.args.items()}
        return True


def _redact_arg(value: object) -> object:
    text = value.decode("latin-1") if isinstance(value, bytes) else value
    if isinstance(text, str) and "access_token=" in text.lower():
        return redact_tokens(text)
    return value


_REDACT = RedactTokens()


def install_log_redaction(names: Iterable[str] = REDACTED_LOGGERS) -> None:
    """Put :class:`RedactTokens` on uvicorn's loggers (once; logging configuration keeps it)."""
    for name in names:
        logger = logging.getLogger(name)
        if _REDACT not in logger.filters:
            logger.addFilter(_REDACT)


def token_digest(token: str) -> str:
    """SHA-256 hex digest of a bearer token, as stored in ``api.api_keys``."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def key_matches(token: str, digests: Iterable[str]) -> bool:
    """Constant-time check of ``token`` against every digest (no early exit)."""
    got = token_digest(token).encode()
    ok = False
    for digest in digests:
        ok |= hmac.compare_digest(got, digest.encode())
    return ok


@functools.lru_cache(maxsize=4096)
def is_loopback(host: str | None) -> bool:
    if not host:
        return False
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return host == "localhost"


def is_protected(path: str) -> bool:
    return path == "/api" or path.startswith(PROTECTED_PREFIXES)


def _bearer(scope: Scope) -> str | None:
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
            return None
    qs = scope.get("query_string", b"")
    if b"access_token=" in qs:
        tokens = parse_qs(qs.decode("latin-1")).get("access_token")
        if tokens:
            return tokens[0]
    return None


def _header(scope: Scope, wanted: bytes) -> bytes | None:
    for name, value in scope.get("headers", ()):
        if name == wanted:
            return value
    return None


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replay_receive() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replay_receive


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class GuardMiddleware:
    """API keys or loopback-only access, and the request body limit (see module doc)."""

    def __init__(self, app: ASGIApp, *, api_keys: tuple[str, ...], max_request_bytes: int) -> None:
        self.app = app
        self.digests = tuple(api_keys)
        self.max_request_bytes = max_request_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        denied = self._check(scope)
        if denied is not None:
            status, code, message = denied
            await self._deny(scope, send, status, code, message)
            return
        if scope["type"] == "http":
            length = _content_length(scope)
            if length is not None and length > self.max_request_bytes:
                await self._deny(scope, send, 413, "payload_too_large", self._too_large_message())
                return
            if length is None and _header(scope, b"transfer-encoding"):
                buffered = await self._read_body(receive)
                if buffered is None:
                    await self._deny(scope, send, 413, "payload_too_large", self._too_large_message())
                    return
                receive = _replay(buffered, receive)
            else:
                receive = self._limited(receive)
        await self.app(scope, receive, send)

    async def _read_body(self, receive: Receive) -> list[Message] | None:
        """A chunked body read up front (it is small by contract); ``None`` when over the limit."""
        messages, seen = [], 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                return messages
            seen += len(message.get("body", b""))
            if seen > self.max_request_bytes:
                return None
            if not message.get("more_body", False):
                return messages

    def _too_large_message(self) -> str:
        return f"request body over api.max_request_bytes = {self.max_request_bytes} bytes; send less"

    def _check(self, scope: Scope) -> tuple[int, str, str] | None:
        if not is_protected(scope.get("path", "")):
            return None
        if scope["type"] == "http" and scope.get("method") == "OPTIONS":
            return None  # CORS preflight carries no credentials
        if self.digests:
            token = _bearer(scope)
            if token is None:
                return 401, "unauthorized", "missing API key: send the header 'Authorization: Bearer <token>'"
            if not key_matches(token, self.digests):
                return 401, "unauthorized", "invalid API key: the bearer token is not one of api.api_keys"
            return None
        client = scope.get("client")
        if not is_loopback(client[0] if client else None):
            return 403, "forbidden", (
                "no API key is configured, so access is open to loopback clients only; "
                "set api.api_keys (SHA-256 digests of tokens) to serve other hosts"
            )
        return None

    def _limited(self, receive: Receive) -> Receive:
        seen = 0
        limit = self.max_request_bytes

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise PayloadTooLarge(self._too_large_message(), details={"max_request_bytes": limit})
            return message

        return limited_receive

    async def _deny(self, scope: Scope, send: Send, status: int, code: str, message: str) -> None:
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": f"{status} {code}"})
            return
        body = error_bytes(status, code, message)
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if status == 401:
            headers.append((b"www-authenticate", b"Bearer"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def log_access_mode(api_keys: tuple[str, ...]) -> str:
    """Say at start-up who may use the API; returns the line logged."""
    if api_keys:
        line = f"API access: bearer token required ({len(api_keys)} key(s) configured)"
    else:
        line = "API access: no API key configured, open access for loopback clients only (others get 403)"
    if api_keys:
        log.info(line)
    else:
        log.warning(line)
    return line
