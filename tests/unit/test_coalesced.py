"""Callers of a :class:`service.api.db.Coalesced` that arrive during a call share it; later ones start anew."""

from __future__ import annotations

import asyncio

import pytest

from service.api.db import Coalesced
from tests.api_helpers import Held, until_set


def test_callers_during_a_call_share_it_and_later_ones_start_a_new_one():
    async def main() -> None:
        held = Held()
        shared = Coalesced(held)
        first = asyncio.ensure_future(shared())
        await until_set(held.entered)
        joined = [asyncio.ensure_future(shared()) for _ in range(5)]
        await asyncio.sleep(0.02)
        held.release.set()
        assert await first == 1 and await asyncio.gather(*joined) == [1] * 5
        assert held.calls == 1
        assert await shared() == 2  # after the call returned: computed again, never reused
        assert held.calls == 2

    asyncio.run(main())


def test_a_caller_that_goes_away_leaves_the_call_to_the_others():
    async def main() -> None:
        held = Held()
        shared = Coalesced(held)
        leaver = asyncio.ensure_future(shared())
        await until_set(held.entered)
        stayer = asyncio.ensure_future(shared())
        await asyncio.sleep(0.01)
        leaver.cancel()
        held.release.set()
        assert await stayer == 1
        with pytest.raises(asyncio.CancelledError):
            await leaver

    asyncio.run(main())


def test_a_failed_call_fails_its_callers_and_the_next_caller_tries_again():
    async def main() -> None:
        held = Held()
        held.fail = True
        shared = Coalesced(held)
        callers = [asyncio.ensure_future(shared())]
        await until_set(held.entered)
        callers.append(asyncio.ensure_future(shared()))
        await asyncio.sleep(0.01)
        held.release.set()
        results = await asyncio.gather(*callers, return_exceptions=True)
        assert [str(r) for r in results] == ["call 1 failed", "call 1 failed"]
        held.fail = False
        assert await shared() == 2

    asyncio.run(main())
