"""service.risk.webhooks: Standard Webhooks signatures and delivery to real receivers on loopback."""

from __future__ import annotations

import json
import socket
import threading
import time
from datetime import UTC, datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import standardwebhooks

from ingest.errors import ConfigError
from service.risk.alerts import AlertEngine, AlertMinute, AlertRule
from service.risk.webhooks import (
    MemoryOutbox,
    Webhook,
    WebhookDeliverer,
    message_body,
    new_secret,
    outbox_messages,
    secret_key,
    sign,
)

MIN = 60_000
T0 = 1_760_000_000_000 // MIN * MIN


class Receiver:
    """An HTTP server on loopback: answers 500 to the first ``fail`` requests, or hangs while ``hang`` is set."""

    def __init__(self, fail: int = 0, hang: bool = False) -> None:
        self.requests: list[tuple[int, dict[str, str], bytes]] = []
        self.fail = fail
        self.release = threading.Event()
        self.hang = hang
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers["content-length"]))
                if receiver.hang:
                    receiver.release.wait(10)
                status = 500 if len(receiver.requests) < receiver.fail else 204
                receiver.requests.append((status, {k.lower(): v for k, v in self.headers.items()}, body))
                self.send_response(status)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"

    def close(self) -> None:
        self.release.set()
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receivers():
    made: list[Receiver] = []

    def make(**kw):
        made.append(Receiver(**kw))
        return made[-1]

    yield make
    for r in made:
        r.close()


def episode_events():
    eng = AlertEngine([AlertRule("hot", above_ln_deci=5.0, for_minutes=1, clear_minutes=2)])
    seq = [6.0, 8.0, 1.0, 1.0]
    return eng.run(("messina", AlertMinute(T0 + i * MIN, x, 3, "normal", 40.0)) for i, x in enumerate(seq))


def wait_for(cond, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_signature_is_the_standard_one():
    secret = new_secret()
    body = message_body("alert.opened", "2026-01-10T23:30:00Z", {"area": "messina"})
    now = int(time.time())
    mine = sign(secret, "msg_1", now, body)
    theirs = standardwebhooks.Webhook(secret).sign("msg_1", datetime.fromtimestamp(now, UTC), body)
    assert mine == theirs
    headers = {"webhook-id": "msg_1", "webhook-timestamp": str(now), "webhook-signature": mine}
    assert standardwebhooks.Webhook(secret).verify(body, headers)["data"] == {"area": "messina"}
    with pytest.raises(standardwebhooks.WebhookVerificationError):
        standardwebhooks.Webhook(secret).verify(body + b" ", headers)
    for bad in ("abc", "whsec_!!!", "whsec_" + "QUJD"):
        with pytest.raises(ConfigError):
            secret_key(bad)


def test_fails_twice_then_accepts_once_per_state_change_in_order(receivers):
    rcv = receivers(fail=2)
    secret = new_secret()
    events = episode_events()
    assert [e.kind for e in events] == ["opened", "peak", "closed"]
    outbox = MemoryOutbox()
    hooks = [Webhook(rcv.url, secret), Webhook("http://127.0.0.1:9/never", secret, rules=("other",))]
    for msg in outbox_messages(events, hooks) + outbox_messages(events, hooks):  # enqueued twice: kept once
        outbox.enqueue(*msg)
    assert len(outbox.pending(100)) == 3  # the second webhook wants another rule
    deliverer = WebhookDeliverer(outbox, hooks, retry_min_s=0.05, retry_max_s=0.2, poll_s=0.02, timeout_s=2.0).start()
    try:
        assert wait_for(lambda: not outbox.pending(100))
    finally:
        assert deliverer.stop()
    accepted = [r for r in rcv.requests if r[0] == 204]
    assert [r[0] for r in rcv.requests] == [500, 500, 204, 204, 204]
    assert [h["webhook-id"] for _, h, _ in accepted] == [e.id for e in events]  # once each, in order
    assert {h["webhook-id"] for _, h, _ in rcv.requests[:3]} == {events[0].id}  # retries keep the id
    for _, headers, body in rcv.requests:
        doc = standardwebhooks.Webhook(secret).verify(body, headers)
        assert doc["type"] in ("alert.opened", "alert.peak", "alert.closed")
    docs = [json.loads(b) for _, _, b in accepted]
    assert [d["type"] for d in docs] == ["alert.opened", "alert.peak", "alert.closed"]
    assert docs[2]["data"]["state"] == "closed" and docs[1]["data"]["peak_ln_deci"] == 8.0
    assert docs[0]["timestamp"] == datetime.fromtimestamp(T0 / 1000, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    c = deliverer.counters.snapshot()
    assert (c["delivered"], c["retried"], c["failed"]) == (3, 2, 0)
    assert "500" in c["last_error"]


def test_a_hanging_receiver_does_not_slow_the_caller(receivers):
    rcv = receivers(hang=True)
    outbox = MemoryOutbox()
    hooks = [Webhook(rcv.url, new_secret())]
    deliverer = WebhookDeliverer(outbox, hooks, timeout_s=0.3, retry_min_s=0.05, poll_s=0.02).start()
    engine = AlertEngine([AlertRule("hot", above_ln_deci=5.0, for_minutes=1, clear_minutes=1, cooldown_minutes=0)])
    slowest = 0.0
    try:
        for i in range(200):  # minutes keep closing: open, close, open, ... each enqueues messages
            start = time.perf_counter()
            events = engine.step("messina", AlertMinute(T0 + i * MIN, 6.0 if i % 2 == 0 else 1.0, 3))
            for msg in outbox_messages(events, hooks):
                outbox.enqueue(*msg)
            deliverer.wake()
            slowest = max(slowest, time.perf_counter() - start)
        assert wait_for(lambda: deliverer.counters.snapshot()["retried"] >= 1, 5.0)
    finally:
        stopped = deliverer.stop(timeout_s=2.0)
    assert slowest < 0.05  # far under one POST timeout
    assert stopped
    assert len(outbox.pending(1000)) == 200  # nothing delivered, nothing lost
    assert "timed out" in deliverer.counters.snapshot()["last_error"].lower()


def test_gives_up_after_max_attempts_and_moves_on():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead_url = f"http://127.0.0.1:{s.getsockname()[1]}/hook"
    outbox = MemoryOutbox()
    secret = new_secret()
    outbox.enqueue("msg_a", dead_url, b"{}")
    outbox.enqueue("msg_b", dead_url, b"{}")
    outbox.enqueue("msg_c", "http://127.0.0.1:9/removed", b"{}")  # a receiver taken out of the config
    clock = [1000.0]
    d = WebhookDeliverer(outbox, [Webhook(dead_url, secret)], max_attempts=2, retry_min_s=10.0, timeout_s=1.0,
                         clock=lambda: clock[0])
    assert d.run_once() == 2  # msg_b waits behind msg_a; msg_c is given up at once
    assert outbox.state_of(3) == "dead" and "no longer configured" in outbox.errors[3]
    assert d.run_once() == 0  # backing off
    clock[0] += 10.0
    assert d.run_once() == 2  # msg_a gives up; msg_b's first attempt follows
    assert outbox.state_of(1) == "dead" and outbox.state_of(2) == "pending"
    c = d.counters.snapshot()
    assert (c["failed"], c["retried"], c["delivered"]) == (2, 2, 0)  # msg_a and msg_c given up
    assert d.backoff_s(1) == 10.0 and d.backoff_s(3) == 40.0


def test_deliverer_from_settings(tmp_path):
    from service.settings import load_settings

    secret = new_secret()
    cfg = tmp_path / "deci.toml"
    cfg.write_text(
        "[alerts]\nmax_attempts = 4\ntimeout_s = 1.5\n[[alerts.rules]]\nname = 'r'\nlevel = 'high'\n"
        f"[[alerts.webhooks]]\nurl = 'http://127.0.0.1:9/x'\nsecret = '{secret}'\n"
        "[[areas]]\nname = 'm'\nbbox = [0, 0, 1, 1]\n",
        encoding="utf-8",
    )
    d = WebhookDeliverer.from_settings(MemoryOutbox(), load_settings(cfg, environ={}))
    assert (d.max_attempts, d.timeout_s, d.secrets) == (4, 1.5, {"http://127.0.0.1:9/x": secret})
