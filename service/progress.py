"""Progress of long jobs: a tqdm bar on a terminal, plain log lines otherwise."""

from __future__ import annotations

import logging
import sys
import time
from typing import TextIO

log = logging.getLogger("deci.progress")


class Progress:
    """Reports rows and minutes done, the rate and the ETA of a long job.

    On a terminal it draws a tqdm bar over ``total`` units (for example input
    bytes or months); elsewhere it logs one line every ``every_s`` seconds.

    Parameters
    ----------
    total : int or None
        Units of work in all (None when unknown: no ETA).
    unit : str
        Name of the unit (``"B"`` for bytes is scaled).
    desc : str
        Label of the job.
    stream : file, optional
        Where the bar goes (stderr by default); a non-terminal stream gets log lines.
    """

    def __init__(
        self,
        total: int | None,
        *,
        unit: str = "month",
        desc: str = "",
        stream: TextIO | None = None,
        every_s: float = 10.0,
        enabled: bool = True,
    ) -> None:
        self.total = total
        self.unit = unit
        self.desc = desc
        self.done = 0
        self.rows = 0
        self.minutes = 0
        self.started = time.monotonic()
        self._last_log = self.started
        self._every_s = every_s
        self._stream = stream or sys.stderr
        self._bar = None
        if enabled and getattr(self._stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self._bar = tqdm(
                total=total, unit=unit, desc=desc, file=self._stream, dynamic_ncols=True,
                unit_scale=(unit == "B"),
            )
        self.enabled = enabled

    def update(self, units: int = 0, *, rows: int = 0, minutes: int = 0) -> None:
        self.done += units
        self.rows += rows
        self.minutes += minutes
        if not self.enabled:
            return
        if self._bar is not None:
            if self.rows or self.minutes:
                self._bar.set_postfix_str(f"{self.rows:,} reports, {self.minutes:,} minutes", refresh=False)
            self._bar.update(units)
            return
        now = time.monotonic()
        if now - self._last_log >= self._every_s:
            self._last_log = now
            log.info("%s", self.line())

    def line(self) -> str:
        elapsed = max(time.monotonic() - self.started, 1e-9)
        parts = [f"{self.desc}: {self.done:,}" + (f"/{self.total:,}" if self.total else "") + f" {self.unit}"]
        if self.rows or self.minutes:
            parts += [
                f"{self.rows:,} reports ({self.rows / elapsed:,.0f}/s)",
                f"{self.minutes:,} minutes ({self.minutes / elapsed:,.1f}/s)",
            ]
        else:
            parts.append(f"{self.done / elapsed:,.0f} {self.unit}/s")
        if self.total and self.done:
            eta = elapsed * (self.total - self.done) / self.done
            parts.append(f"ETA {eta:,.0f} s")
        return ", ".join(parts)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
