"""Alert webhooks: Standard Webhooks 1.0 signing and an at-least-once delivery loop.

Every alert state change becomes one message per matching webhook, kept in a
persistent **outbox** (the store's ``webhook_outbox`` table; any object with
the :class:`Outbox` methods). A :class:`WebhookDeliverer` thread posts due
messages, in order per URL, and marks them delivered, or failed with the time
of the next attempt (exponential backoff, ``retry_min_s`` doubling up to
``retry_max_s``) until ``max_attempts``, after which the message is given up
(kept, marked dead). Minute processing only enqueues: a dead or hanging
receiver costs it nothing (each POST has ``timeout_s``, in the deliverer's
own thread).

The message (https://www.standardwebhooks.com, version 1.0):

* body: ``{"type": "alert.opened"|"alert.peak"|"alert.closed", "timestamp":
  ISO 8601 UTC of the change, "data": <the alert>}``;
* headers ``webhook-id`` (one per state change, the same on every retry:
  :attr:`service.risk.alerts.AlertEvent.id`), ``webhook-timestamp`` (Unix
  seconds of the attempt) and ``webhook-signature: v1,<base64 HMAC-SHA256
  of "id.timestamp.body">`` keyed with the base64-decoded part of the secret
  ``whsec_<base64>``.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import secrets
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from ingest.errors import ConfigError
from service.risk.alerts import AlertEvent, minute_iso

SECRET_PREFIX = "whsec_"

EVENT_TYPES = ("alert.opened", "alert.peak", "alert.closed")


# --------------------------------------------------------------------------- signing


def secret_key(secret: str) -> bytes:
    """The HMAC key of a ``whsec_<base64>`` secret; :class:`ConfigError` for anything else."""
    if not secret.startswith(SECRET_PREFIX):
        raise ConfigError("a webhook secret looks like whsec_<base64>: generate one with service.risk.webhooks.new_secret()")
    text = secret[len(SECRET_PREFIX) :]
    try:
        key = base64.b64decode(text + "=" * (-len(text) % 4), validate=True)
    except (binascii.Error, ValueError):
        raise ConfigError("the webhook secret after whsec_ is not valid base64") from None
    if len(key) < 16:
        raise ConfigError("the webhook secret is too short: use at least 16 random bytes (new_secret() gives 32)")
    return key


def new_secret() -> str:
    """A fresh random ``whsec_`` secret (32 bytes)."""
    return SECRET_PREFIX + base64.b64encode(secrets.token_bytes(32)).decode("ascii")


def sign(secret: str, msg_id: str, timestamp_s: int, body: bytes) -> str:
    """``v1,<base64 HMAC-SHA256 of "id.timestamp.body">``."""
    signed = f"{msg_id}.{int(timestamp_s)}.".encode() + body
    mac = hmac.new(secret_key(secret), signed, hashlib.sha256).digest()
    return "v1," + base64.b64encode(mac).decode("ascii")


def signed_headers(secret: str, msg_id: str, timestamp_s: int, body: bytes) -> dict[str, str]:
    """The three Standard Webhooks headers plus ``content-type``."""
    return {
        "content-type": "application/json",
        "webhook-id": msg_id,
        "webhook-timestamp": str(int(timestamp_s)),
        "webhook-signature": sign(secret, msg_id, timestamp_s, body),
    }


def message_body(event_type: str, timestamp_iso: str, alert: Mapping[str, Any]) -> bytes:
    """The JSON body ``{"type", "timestamp", "data"}`` (compact, UTF-8)."""
    if event_type not in EVENT_TYPES:
        raise ValueError(f"event type must be one of {EVENT_TYPES}, not {event_type!r}")
    doc = {"type": event_type, "timestamp": timestamp_iso, "data": dict(alert)}
    return json.dumps(doc, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")


# --------------------------------------------------------------------------- the outbox


@dataclass(frozen=True)
class Webhook:
    """One ``[[alerts.webhooks]]`` target; ``rules`` empty = every rule."""

    url: str
    secret: str
    rules: tuple[str, ...] = ()

    def wants(self, rule: str) -> bool:
        return not self.rules or rule in self.rules

    @classmethod
    def from_settings(cls, hook: Any) -> Webhook:
        return cls(url=hook.url, secret=hook.secret, rules=tuple(hook.rules))


@dataclass(frozen=True)
class OutboxMessage:
    """One message to deliver (a ``webhook_outbox`` row).

    ``seq`` orders messages (the store's autoincrement id); ``msg_id`` is the
    ``webhook-id``; (``msg_id``, ``url``) is unique, so enqueuing the same
    state change twice (a replay after a restart) keeps one message. The
    secret is not stored: the deliverer signs with the configured webhook's.

    A suggested table: ``webhook_outbox(seq INTEGER PRIMARY KEY, msg_id, url,
    body TEXT, attempts, next_attempt (UTC), state 'pending'|'delivered'|'failed',
    last_error, created, delivered)`` with a unique index on ``(msg_id, url)``,
    rows inserted in the same transaction as the minute and its alerts.
    """

    seq: int
    msg_id: str
    url: str
    body: bytes
    attempts: int = 0
    next_attempt_s: float = 0.0
    created_s: float = 0.0


class Outbox(Protocol):
    """What the deliverer needs of the persistent outbox."""

    def pending(self, limit: int) -> Sequence[OutboxMessage]:
        """Messages neither delivered nor given up, by ``seq`` (due or not: order per URL is kept)."""
        ...

    def mark_delivered(self, seq: int, at_s: float) -> None: ...

    def mark_failed(self, seq: int, attempts: int, next_attempt_s: float | None, error: str) -> None:
        """Record a failed attempt; ``next_attempt_s`` ``None`` = given up after ``attempts``."""
        ...


def outbox_messages(
    events: Iterable[AlertEvent],
    webhooks: Sequence[Webhook],
    *,
    alert_data: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[tuple[str, str, bytes]]:
    """``(msg_id, url, body)`` for every event and every webhook that wants its rule, in event order.

    The alert data is ``event.episode.as_dict()``, or ``alert_data[event.id]``
    when given (the integrator adds the store's ``id`` to the alert that way).
    """
    out = []
    for ev in events:
        data = (alert_data or {}).get(ev.id) or ev.episode.as_dict()
        body = message_body(ev.type, minute_iso(ev.minute_ms) or "", data)
        for hook in webhooks:
            if hook.wants(ev.episode.rule):
                out.append((ev.id, hook.url, body))
    return out


class MemoryOutbox:
    """An in-memory :class:`Outbox` (tests, and the reference of the semantics the store's table keeps)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rows: dict[int, OutboxMessage] = {}
        self._state: dict[int, str] = {}  # pending | delivered | dead
        self._keys: set[tuple[str, str]] = set()
        self.errors: dict[int, str] = {}
        self._next = 1

    def enqueue(self, msg_id: str, url: str, body: bytes, *, now_s: float = 0.0) -> bool:
        """Add a message; ``False`` (nothing added) when (msg_id, url) is already there."""
        with self._lock:
            if (msg_id, url) in self._keys:
                return False
            seq = self._next
            self._next += 1
            self._keys.add((msg_id, url))
            self._rows[seq] = OutboxMessage(seq, msg_id, url, body, 0, now_s, now_s)
            self._state[seq] = "pending"
            return True

    def pending(self, limit: int) -> list[OutboxMessage]:
        with self._lock:
            return [self._rows[s] for s in sorted(self._rows) if self._state[s] == "pending"][:limit]

    def mark_delivered(self, seq: int, at_s: float) -> None:
        with self._lock:
            self._state[seq] = "delivered"

    def mark_failed(self, seq: int, attempts: int, next_attempt_s: float | None, error: str) -> None:
        with self._lock:
            row = self._rows[seq]
            self._rows[seq] = replace(row, attempts=attempts, next_attempt_s=next_attempt_s or row.next_attempt_s)
            self.errors[seq] = error
            if next_attempt_s is None:
                self._state[seq] = "dead"

    def state_of(self, seq: int) -> str:
        with self._lock:
            return self._state[seq]


# --------------------------------------------------------------------------- delivery


@dataclass
class DeliveryCounters:
    """``deci_webhook_deliveries_total{result}`` and the last error, for ``/metrics`` and ``/readyz``."""

    delivered: int = 0
    retried: int = 0
    """Failed attempts that will be retried."""
    failed: int = 0
    """Messages given up after ``max_attempts``."""
    last_error: str | None = None
    last_error_at_s: float | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {
                "delivered": self.delivered,
                "retried": self.retried,
                "failed": self.failed,
                "last_error": self.last_error,
                "last_error_at_s": self.last_error_at_s,
            }


def post(url: str, body: bytes, headers: Mapping[str, str], timeout_s: float) -> None:
    """POST ``body``; raises ``OSError`` (``urllib.error.URLError``/``HTTPError``, timeouts) unless 2xx."""
    req = urllib.request.Request(url, data=body, headers=dict(headers), method="POST")
    with urllib.request.urlopen(req, timeout=timeout_s) as resp:  # noqa: S310 - configured http(s) URL
        status = resp.status
        resp.read(65536)
    if not 200 <= status < 300:
        raise urllib.error.HTTPError(url, status, f"HTTP {status}", None, None)  # type: ignore[arg-type]


class WebhookDeliverer:
    """Delivers an :class:`Outbox` in a thread of its own.

    Parameters
    ----------
    outbox : Outbox
        The persistent messages.
    webhooks : sequence of Webhook
        The configured receivers: each message is signed with its URL's
        secret; a message to a URL no longer configured is given up.
    max_attempts : int
        Attempts per message before it is given up.
    timeout_s : float
        Timeout of each POST (connect and read).
    retry_min_s, retry_max_s : float
        Wait after the first failed attempt, doubling per attempt up to ``retry_max_s``.
    poll_s : float
        How often the outbox is looked at when nobody calls :meth:`wake`.
    clock : callable
        Seconds since the epoch (``time.time``).
    sender : callable
        ``sender(url, body, headers, timeout_s)``, raising on failure (:func:`post`).
    """

    def __init__(
        self,
        outbox: Outbox,
        webhooks: Sequence[Webhook],
        *,
        max_attempts: int = 8,
        timeout_s: float = 5.0,
        retry_min_s: float = 1.0,
        retry_max_s: float = 600.0,
        poll_s: float = 1.0,
        batch: int = 100,
        clock: Callable[[], float] = time.time,
        sender: Callable[[str, bytes, Mapping[str, str], float], None] = post,
    ) -> None:
        if max_attempts < 1:
            raise ValueError("max_attempts must be >= 1")
        self.outbox = outbox
        self.secrets = {hook.url: hook.secret for hook in webhooks}
        self.max_attempts = max_attempts
        self.timeout_s = timeout_s
        self.retry_min_s = retry_min_s
        self.retry_max_s = retry_max_s
        self.poll_s = poll_s
        self.batch = batch
        self.clock = clock
        self.sender = sender
        self.counters = DeliveryCounters()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def from_settings(cls, outbox: Outbox, settings: Any, **kwargs: Any) -> WebhookDeliverer:
        """A deliverer for ``settings.alerts`` (webhooks, max_attempts, timeout_s, retry_min_s, retry_max_s)."""
        a = settings.alerts
        return cls(
            outbox,
            [Webhook.from_settings(h) for h in a.webhooks],
            max_attempts=a.max_attempts,
            timeout_s=a.timeout_s,
            retry_min_s=a.retry_min_s,
            retry_max_s=a.retry_max_s,
            **kwargs,
        )

    def backoff_s(self, attempts: int) -> float:
        """Wait after the ``attempts``-th failed attempt: ``retry_min_s · 2^(attempts-1)``, capped."""
        return float(min(self.retry_max_s, self.retry_min_s * 2.0 ** (attempts - 1)))

    def run_once(self) -> int:
        """One pass: post every due message whose URL has no earlier pending one; returns attempts made."""
        now = self.clock()
        blocked: set[str] = set()
        tried = 0
        for msg in self.outbox.pending(self.batch):
            if self._stop.is_set():
                break
            if msg.url in blocked:
                continue
            if msg.next_attempt_s > now:
                blocked.add(msg.url)  # keep order: nothing after it to this URL goes first
                continue
            tried += 1
            ts = int(self.clock())
            secret = self.secrets.get(msg.url)
            try:
                if secret is None:
                    raise LookupError("this webhook is no longer configured")
                self.sender(msg.url, msg.body, signed_headers(secret, msg.msg_id, ts, msg.body), self.timeout_s)
            except Exception as exc:  # any failure of the receiver or the network is a failed attempt
                attempts = msg.attempts + 1
                error = f"{msg.url}: {type(exc).__name__}: {exc}"
                give_up = attempts >= self.max_attempts or secret is None
                if not give_up:
                    blocked.add(msg.url)  # the next message to this URL waits for this one
                nxt = None if give_up else self.clock() + self.backoff_s(attempts)
                self.outbox.mark_failed(msg.seq, attempts, nxt, error)
                with self.counters._lock:
                    if give_up:
                        self.counters.failed += 1
                    else:
                        self.counters.retried += 1
                    self.counters.last_error = error
                    self.counters.last_error_at_s = self.clock()
                continue
            self.outbox.mark_delivered(msg.seq, self.clock())
            with self.counters._lock:
                self.counters.delivered += 1
        return tried

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.run_once()
            except Exception as exc:  # the outbox itself failed (store down): note it and keep going
                with self.counters._lock:
                    self.counters.last_error = f"outbox: {type(exc).__name__}: {exc}"
                    self.counters.last_error_at_s = self.clock()
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def start(self) -> WebhookDeliverer:
        """Start the delivery thread (a daemon: it never keeps the process alive)."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name="deci-webhooks", daemon=True)
            self._thread.start()
        return self

    def wake(self) -> None:
        """New messages were enqueued: look now instead of at the next poll."""
        self._wake.set()

    def stop(self, timeout_s: float | None = None) -> bool:
        """Ask the thread to stop; waits at most ``timeout_s`` (default: one POST timeout + 1 s). True when it ended."""
        self._stop.set()
        self._wake.set()
        if self._thread is None:
            return True
        self._thread.join(self.timeout_s + 1.0 if timeout_s is None else timeout_s)
        return not self._thread.is_alive()
