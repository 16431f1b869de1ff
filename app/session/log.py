"""The session's event log: an append-only, fsynced JSON-lines file, and the registration state it describes.

Every line is one event ``{"event": kind, "seq": n, "t": time, ...}``. The state-changing events
(``STATE_EVENTS``) fold into the current registration (:func:`parse_log`); ``status``, ``suggestion``,
``export``, ``hardware`` ... are informational. An action that was logged and then failed is followed by a
``failed`` event naming its ``seq``: it did not happen, and :func:`parse_log` leaves it out, so a log
resumes to exactly the state the operator saw.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .model import ContactRecord, MissRecord, SessionSettings, SettingsError

LOG_FORMAT = 1
# Events that change the registration state (everything else in the log is informational).
STATE_EVENTS = ("session", "settings", "mesh", "start", "contact", "miss", "undo", "reject", "reset")


def json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


class EventLog:
    """Append-only JSON-lines file; every line is flushed and fsynced before ``append`` returns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path).expanduser()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        self._f = open(self.path, "a+b")  # noqa: SIM115 - kept open for the session's lifetime
        self._lock = threading.Lock()
        self.seq = 0
        if not new:
            # A crash mid-write can leave a partial last line: start on a fresh line so it stays the only
            # unreadable one (read_log skips it).
            self._f.seek(0, os.SEEK_END)
            if self._f.tell() > 0:
                self._f.seek(-1, os.SEEK_END)
                if self._f.read(1) != b"\n":
                    self._f.write(b"\n")
            self.seq = max((int(e.get("seq", 0)) for e in read_log(self.path)), default=0)
        else:
            fsync_dir(self.path.parent)

    def append(self, event: str, **data) -> dict:
        with self._lock:
            self.seq += 1
            rec = {"event": event, "seq": self.seq, "t": round(time.time(), 6), **data}
            line = json.dumps(rec, default=json_default, separators=(",", ":")) + "\n"
            self._f.write(line.encode())
            self._f.flush()
            os.fsync(self._f.fileno())
            return rec

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def read_log(path: str | Path) -> Iterator[dict]:
    """The events of a log, in order. Unreadable lines (a write cut by a crash) are skipped."""
    with open(Path(path).expanduser(), encoding="utf-8", errors="replace") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and "event" in rec:
                yield rec


def done_events(events: Iterable[dict]) -> list[dict]:
    """The events that happened: without those a later ``failed`` event names (by ``seq``)."""
    events = list(events)
    failed = {e.get("failed_seq") for e in events if e["event"] == "failed"}
    return [e for e in events if e["event"] != "failed" and e.get("seq") not in failed]


@dataclass
class LoggedState:
    """The registration state a log describes (after its last mesh / reset)."""

    settings: SessionSettings
    mesh_spec: str | None
    indicated_point: np.ndarray | None
    contacts: list[ContactRecord]
    rejected: list[ContactRecord]
    next_id: int
    statuses: list[dict]  # the status events of the current registration, in order
    suggestions: list[dict]
    events: int
    misses: list[MissRecord] = field(default_factory=list)  # guarded moves that found nothing, in order


def parse_log(path: str | Path) -> LoggedState:
    """Fold a log's state-changing events into the current registration (see the module docstring).

    A ``settings`` event whose values are out of range is skipped: older versions logged a refused
    change (e.g. a NaN tolerance) before refusing it."""
    settings = SessionSettings()
    mesh_spec = None
    indicated = None
    contacts: list[ContactRecord] = []
    rejected: list[ContactRecord] = []
    misses: list[MissRecord] = []
    statuses: list[dict] = []
    suggestions: list[dict] = []
    next_id = 0
    events = list(read_log(path))
    for ev in done_events(events):
        kind = ev["event"]
        if kind == "session":
            settings = SessionSettings.from_dict(ev.get("settings", {}))
        elif kind == "settings":
            try:
                settings = SessionSettings.from_dict({**settings.to_dict(), **ev.get("changes", {})})
            except SettingsError:
                continue
        elif kind in ("mesh", "reset"):
            if kind == "mesh":
                mesh_spec = ev["spec"]
                settings = settings.changed(object=ev["spec"])
            indicated, contacts, rejected, misses, statuses, suggestions = None, [], [], [], [], []
        elif kind == "start":
            c = ev["contact"]
            indicated = None if ev.get("indicated_point") is None else np.asarray(ev["indicated_point"], float)
            contacts = [ContactRecord.from_json(c)]
            rejected, misses, statuses, suggestions = [], [], [], []
            next_id = max(next_id, c["id"] + 1)
        elif kind == "contact":
            contacts.append(ContactRecord.from_json(ev))
            next_id = max(next_id, ev["id"] + 1)
        elif kind == "miss":
            if contacts:
                misses.append(MissRecord.from_json(ev))
            next_id = max(next_id, ev["id"] + 1)
        elif kind == "undo":
            if contacts and contacts[-1].id == ev["id"]:
                contacts.pop()
                if not contacts:
                    indicated, misses = None, []
                statuses = [s for s in statuses if s.get("last_id") != ev["id"]]
        elif kind == "reject":
            keep = [c for c in contacts if c.id != ev["id"]]
            rejected += [c for c in contacts if c.id == ev["id"]]
            contacts = keep
        elif kind == "status":
            statuses.append(ev)
        elif kind == "suggestion":
            suggestions.append(ev)
    # ids are never reused, also those of failed actions
    for ev in events:
        if ev["event"] in ("contact", "miss"):
            next_id = max(next_id, int(ev["id"]) + 1)
        elif ev["event"] == "start":
            next_id = max(next_id, int(ev["contact"]["id"]) + 1)
    return LoggedState(settings, mesh_spec, indicated, contacts, rejected, next_id, statuses, suggestions,
                       len(events), misses)
