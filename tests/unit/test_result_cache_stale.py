"""ResultCache's ``stale_ok``: while one request computes a key for a new store version, the others get
the version before's value (when it was current a moment ago); everyone else waits or gets the new value."""

from __future__ import annotations

import asyncio
import threading

from service.api import db
from service.api.db import ResultCache
from tests.api_helpers import Held, until_set


class Version:
    """A store version moved by hand."""

    def __init__(self) -> None:
        self.token = 1

    def current(self) -> int:
        return self.token


async def second_caller_waits(cache: ResultCache, key: tuple, value: str) -> None:
    """While ``key`` is computed (held) to ``value``, a second ``stale_ok`` caller waits for it: no answer
    before is given to it."""
    call = Held(value)
    computing = asyncio.ensure_future(cache.get(key, call, stale_ok=True))
    await until_set(call.entered)
    second = asyncio.ensure_future(cache.get(key, lambda: "never", stale_ok=True))
    await asyncio.sleep(0.02)
    assert not second.done()
    call.release.set()
    assert await computing == value and await second == value


def test_while_one_computes_the_new_version_stale_ok_callers_get_the_one_before():
    async def main() -> None:
        version = Version()
        cache = ResultCache(version)
        assert await cache.get(("k",), lambda: "v1") == "v1"
        version.token = 2
        call = Held("v2")
        computing = asyncio.ensure_future(cache.get(("k",), call, stale_ok=True))
        await until_set(call.entered)
        assert await cache.get(("k",), lambda: "never", stale_ok=True) == "v1"  # at once, the answer before
        waiting = asyncio.ensure_future(cache.get(("k",), lambda: "never"))  # not stale_ok: waits for v2
        await asyncio.sleep(0.02)
        assert not waiting.done()
        call.release.set()
        assert await computing == "v2" and await waiting == "v2"
        assert await cache.get(("k",), lambda: "never", stale_ok=True) == "v2"
        assert cache.stale_hits == 1

    asyncio.run(main())


def test_a_sequential_caller_always_gets_the_new_value():
    async def main() -> None:
        version = Version()
        cache = ResultCache(version)
        for token in range(1, 6):
            version.token = token
            assert await cache.get(("k",), lambda t=token: f"v{t}", stale_ok=True) == f"v{token}"
        assert cache.stale_hits == 0

    asyncio.run(main())


def test_no_stale_value_for_another_key_nor_one_of_long_ago(monkeypatch):
    async def main() -> None:
        version = Version()
        cache = ResultCache(version)
        await cache.get(("k",), lambda: "v1")
        version.token = 2
        await second_caller_waits(cache, ("other",), "o2")  # ("other",) had no value before
        # a version seen current longer ago than STALE_WITHIN_S: the caller waits for the new value
        monkeypatch.setattr(db, "STALE_WITHIN_S", 0.0)
        version.token = 3
        await second_caller_waits(cache, ("other",), "o3")
        assert cache.stale_hits == 0

    asyncio.run(main())


def test_a_value_computed_across_a_write_is_the_answer_before_for_the_next_round():
    """A computation that a write overtakes is served once and not kept as current, but it is still the
    newest answer of a moment ago: while the next version's is computed, stale_ok callers get it."""
    async def main() -> None:
        version = Version()
        cache = ResultCache(version)
        await cache.get(("k",), lambda: "v1")
        version.token = 2
        call = Held("v2")
        computing = asyncio.ensure_future(cache.get(("k",), call, stale_ok=True))
        await until_set(call.entered)
        version.token = 3  # a write lands while v2 is computed
        call.release.set()
        assert await computing == "v2"
        call = Held("v3")
        computing = asyncio.ensure_future(cache.get(("k",), call, stale_ok=True))
        await until_set(call.entered)
        assert await cache.get(("k",), lambda: "never", stale_ok=True) == "v2"
        call.release.set()
        assert await computing == "v3"
        assert await cache.get(("k",), lambda: "never", stale_ok=True) == "v3"

    asyncio.run(main())


class Marks:
    """A reader's edit count, its read held by the test."""

    def __init__(self) -> None:
        self.count = "0"
        self.reads = 0
        self.entered = threading.Event()
        self.release = threading.Event()
        self.release.set()

    def edit_count(self) -> str:
        self.reads += 1
        self.entered.set()
        assert self.release.wait(10)
        return self.count


def test_settled_lookups_use_the_edit_count_before_while_the_new_one_is_read(monkeypatch):
    async def main() -> None:
        version, marks = Version(), Marks()
        settled = db.SettledCache(marks, version)  # type: ignore[arg-type]
        settled._put(("day",), "0", "answer at 0")
        assert await settled.lookup(("day",)) == "answer at 0"
        version.token, marks.count = 2, "1"  # a write that edits the past
        marks.entered.clear()
        marks.release.clear()
        reading = asyncio.ensure_future(settled.lookup(("day",)))
        await until_set(marks.entered)
        assert await settled.lookup(("day",)) == "answer at 0"  # the count of a moment ago, at once
        marks.release.set()
        assert await reading is None  # the new count drops the answer
        assert await settled.lookup(("day",)) is None
        assert marks.reads == 2

        # a count seen current longer ago than STALE_WITHIN_S: the look-up waits for the read
        monkeypatch.setattr(db, "STALE_WITHIN_S", 0.0)
        settled._put(("day",), "1", "answer at 1")
        version.token, marks.count = 3, "2"
        marks.entered.clear()
        marks.release.clear()
        reading = asyncio.ensure_future(settled.lookup(("day",)))
        await until_set(marks.entered)
        waiting = asyncio.ensure_future(settled.lookup(("day",)))
        await asyncio.sleep(0.02)
        assert not waiting.done()
        marks.release.set()
        assert await reading is None and await waiting is None

    asyncio.run(main())


def test_store_facts_while_read_gives_the_facts_before_only_during_a_read(monkeypatch):
    version = Version()
    facts = db.StoreFacts(version, ttl_s=0.0)  # type: ignore[arg-type]
    assert facts.get("readyz", lambda: "facts 1") == "facts 1"
    assert facts.while_read("readyz") is None  # no read running
    version.token = 2
    call = Held("facts 2")
    reader = threading.Thread(target=lambda: facts.get("readyz", call))
    reader.start()
    assert call.entered.wait(10)
    assert facts.peek("readyz") is None and facts.while_read("readyz") == "facts 1"
    monkeypatch.setattr(db, "STALE_WITHIN_S", -1.0)  # facts from longer ago than the bound: none
    assert facts.while_read("readyz") is None
    call.release.set()
    reader.join(10)
    assert facts.get("readyz", lambda: "facts 3") == "facts 3"  # ttl 0: every get reads again
    assert facts.while_read("readyz") is None


def test_store_facts_marked_as_read_from_the_event_loop_give_the_facts_before():
    """The route marks the read before its thread takes get()'s lock: no gap where others queue too."""
    version = Version()
    facts = db.StoreFacts(version, ttl_s=60.0)  # type: ignore[arg-type]
    facts.get("readyz", lambda: "facts 1")
    version.token = 2
    assert facts.peek("readyz") is None and facts.while_read("readyz") is None
    with facts.reading("readyz"):
        assert facts.while_read("readyz") == "facts 1"
    assert facts.while_read("readyz") is None
