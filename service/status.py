"""Health of the running parts (feed sources, the store writer, ...), shared between processes.

A live worker and an API often run in different processes (``deci ingest`` and ``deci serve``),
so what the worker knows about its faults (a TCP feed down, the data folder read-only) must
reach the API's ``/readyz`` and ``/metrics``. Each process keeps a :class:`StatusBoard` of
components; every change is mirrored to a small JSON heartbeat file in
``<store.data_dir>/status/`` (written atomically, best effort: a failing write is logged once
and the in-process board stays authoritative). :func:`read_status` merges the board of this
process with the fresh files of the others.

States: ``ok``; ``degraded`` (working, with a fault being handled: retrying a write, a feed
reconnecting); ``down`` (not working: no connection, writes failing for longer than allowed).

Example
-------
>>> board = StatusBoard(None, process="doc")
>>> board.set("source:tcp://127.0.0.1:1", "down", "connection refused")
>>> board.snapshot()["source:tcp://127.0.0.1:1"].state
'down'
>>> board.ok("source:tcp://127.0.0.1:1", "connected")
>>> board.snapshot()["source:tcp://127.0.0.1:1"].state
'ok'
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

log = logging.getLogger("deci.status")

State = Literal["ok", "degraded", "down"]
STATES: tuple[str, ...] = ("ok", "degraded", "down")
STATUS_DIR = "status"
"""Folder under ``store.data_dir`` holding one heartbeat file per process."""
STALE_AFTER_S = 180.0
"""A heartbeat file not rewritten for this long belongs to a process that is gone: ignored."""


@dataclass
class ComponentStatus:
    """One component's state: since when, why, and free-form figures."""

    component: str
    state: str
    message: str = ""
    since_s: float = field(default_factory=time.time)
    """Unix time the component entered this state."""
    updated_s: float = field(default_factory=time.time)
    """Unix time of the last report."""
    process: str = ""
    details: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class StatusBoard:
    """Components of one process, mirrored to ``folder/<process>.json`` on every change.

    Parameters
    ----------
    folder : Path or None
        Where the heartbeat file goes (``None``: in-process only).
    process : str
        Name of this process (``worker-1234``); the file name.
    """

    def __init__(self, folder: Path | None, *, process: str | None = None) -> None:
        self.folder = folder
        self.process = process or f"pid{os.getpid()}"
        self._components: dict[str, ComponentStatus] = {}
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()  # one writer of the heartbeat file at a time
        self._write_failed = False

    def set(self, component: str, state: State | str, message: str = "", **details: Any) -> None:
        """Report ``component``'s state (``since_s`` kept while the state does not change)."""
        if state not in STATES:
            raise ValueError(f"state must be one of {', '.join(STATES)}, not {state!r}")
        now = time.time()
        with self._lock:
            old = self._components.get(component)
            since = old.since_s if old is not None and old.state == state else now
            changed = old is None or old.state != state or old.message != message
            self._components[component] = ComponentStatus(
                component, state, message, since, now, self.process, dict(details)
            )
        if changed and state != "ok":
            log.warning("%s is %s: %s", component, state, message)
        elif changed and old is not None:
            log.warning("%s is ok again%s", component, f": {message}" if message else "")
        self.flush()

    def ok(self, component: str, message: str = "", **details: Any) -> None:
        """Shorthand for ``set(component, "ok", ...)``."""
        self.set(component, "ok", message, **details)

    def remove(self, component: str) -> None:
        """Forget ``component`` (a source that was stopped on purpose)."""
        with self._lock:
            self._components.pop(component, None)
        self.flush()

    def snapshot(self) -> dict[str, ComponentStatus]:
        """A copy of this process's components."""
        with self._lock:
            return {k: ComponentStatus(**v.as_dict()) for k, v in self._components.items()}

    @property
    def path(self) -> Path | None:
        return None if self.folder is None else self.folder / f"{self.process}.json"

    def flush(self) -> None:
        """Write the heartbeat file now (also refreshes its age); never raises.

        The source, the store queue and the heartbeat loop flush from their own threads: one
        write at a time, so a reader never gets a file another thread is still writing.
        """
        with self._write_lock:
            self._flush()

    def _flush(self) -> None:
        path = self.path
        if path is None:
            return
        payload = {"process": self.process, "pid": os.getpid(), "written_s": time.time(),
                   "components": [c.as_dict() for c in self.snapshot().values()]}
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(payload, default=str), encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:
            if not self._write_failed:
                log.warning("status: cannot write %s (%s); /readyz of other processes will not see this one",
                            path, exc)
            self._write_failed = True
            return
        if self._write_failed:
            log.warning("status: %s writable again", path)
        self._write_failed = False

    def close(self) -> None:
        """Remove the heartbeat file (a clean stop is not a fault)."""
        path = self.path
        if path is not None:
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass


def read_status(folder: Path | None, board: StatusBoard | None = None, *,
                stale_after_s: float = STALE_AFTER_S) -> dict[str, ComponentStatus]:
    """Components of ``board`` and of every fresh heartbeat file in ``folder``.

    A component reported by several processes keeps the worst state. Unreadable or stale files
    are skipped.
    """
    merged: dict[str, ComponentStatus] = dict(board.snapshot()) if board is not None else {}
    if folder is None or not folder.is_dir():
        return merged
    now = time.time()
    own = board.path if board is not None else None
    try:
        files = sorted(folder.glob("*.json"))
    except OSError:
        return merged
    for path in files:
        if own is not None and path == own:
            continue
        try:
            payload = json.loads(path.read_text(encoding="utf-8"))
            if now - float(payload["written_s"]) > stale_after_s:
                continue
            items = [ComponentStatus(**c) for c in payload["components"]]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        for item in items:
            old = merged.get(item.component)
            if old is None or STATES.index(item.state) > STATES.index(old.state):
                merged[item.component] = item
    return merged


_board: StatusBoard | None = None
_board_lock = threading.Lock()


def board(folder: Path | None = None, *, process: str | None = None) -> StatusBoard:
    """The process-wide board; a call with a ``folder`` (a worker starting) sets where it is mirrored."""
    global _board
    with _board_lock:
        if _board is None:
            _board = StatusBoard(folder, process=process)
        elif folder is not None and _board.folder != folder:
            _board.close()  # the file in the old folder would go stale: remove it now
            _board.folder = folder
            if process:
                _board.process = process
        return _board


def status_dir(settings: Any) -> Path:
    """``<store.data_dir>/status`` of a :class:`service.settings.Settings`."""
    return Path(settings.data_dir) / STATUS_DIR
