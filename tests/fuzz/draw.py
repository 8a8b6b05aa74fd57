"""One source of choices for the input generators, backed by hypothesis or by a seeded ``random.Random``.

The generators in :mod:`tests.fuzz.nmea_cases` and :mod:`tests.fuzz.export_cases`
take a :class:`Draw` and ask it for integers, choices and text. Under
hypothesis (:class:`HypothesisDraw`) every choice is a hypothesis draw, so a
failing input shrinks to a small one; in the long run (:class:`RandomDraw`)
the same generators run at the speed of ``random``.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

from hypothesis import strategies as st

T = TypeVar("T")

# characters that matter to the NMEA and CSV parsers, and a few that break encodings
SPECIAL_CHARS = "!$\\*,:;0123456789ABCDEFabcdef-.+ eE\r\t\"'\x00\x7f\u00e9\u00ff\ufeff\ufffd\u2028\U0001f6a2"


class Draw(Protocol):
    def int(self, lo: int, hi: int) -> int: ...

    def choice(self, seq: Sequence[T]) -> T: ...

    def chance(self, p: float) -> bool: ...

    def text(self, max_size: int) -> str: ...


class RandomDraw:
    """Choices from a seeded ``random.Random`` (the long run)."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng

    def int(self, lo: int, hi: int) -> int:
        return self.rng.randint(lo, hi)

    def choice(self, seq: Sequence[T]) -> T:
        return seq[self.rng.randrange(len(seq))]

    def chance(self, p: float) -> bool:
        return self.rng.random() < p

    def text(self, max_size: int) -> str:
        n = self.rng.randint(0, max_size)
        rng = self.rng
        out = []
        for _ in range(n):
            if rng.random() < 0.8:
                out.append(SPECIAL_CHARS[rng.randrange(len(SPECIAL_CHARS))])
            else:
                out.append(chr(rng.choice((rng.randrange(0x20, 0x7f), rng.randrange(0x80, 0x3000),
                                           rng.randrange(0, 0x20)))))
        return "".join(out)


class HypothesisDraw:
    """Choices as hypothesis draws (the bounded tests: failures shrink)."""

    def __init__(self, draw: Callable[[st.SearchStrategy[Any]], Any]) -> None:
        self.draw = draw

    def int(self, lo: int, hi: int) -> int:
        return self.draw(st.integers(lo, hi))

    def choice(self, seq: Sequence[T]) -> T:
        return seq[self.draw(st.integers(0, len(seq) - 1))]

    def chance(self, p: float) -> bool:
        # shrinks towards "no": 0 maps to False, so minimal examples keep few mutations
        return self.draw(st.integers(0, 999)) >= 1000 - int(p * 1000)

    def text(self, max_size: int) -> str:
        chars = st.sampled_from(SPECIAL_CHARS) | st.characters(codec="utf-8")
        return self.draw(st.text(alphabet=chars, max_size=max_size))
