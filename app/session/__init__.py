"""One registration: the operator's actions as methods, an event log, resume and replay.

Everything the operator can do in the web app is a method of :class:`Session` (docs/design.md, "App"): load a
mesh, start from the first touch, add a contact (probe ball centre in robot coordinates), record a guarded
move that found nothing (a miss: free space), skip a suggestion, undo the last contact, reject a contact as an
outlier, change a setting, reset, export. The web app, the scripted operator and the tests all drive this same
class.

Event log (:mod:`.log`). Every state-changing action is appended to a JSON-lines file *before* it is
computed, then flushed and fsynced, so a crash (even ``kill -9`` in the middle of a filter update) loses no
contact: ``Session.resume(log)`` rebuilds the state from the log and continues appending to it. The log
records only what was done: a refused action (bad input, a setting out of range, the wrong phase) raises
:class:`SessionError` before anything is logged; an action that fails while it is computed puts the
state back and logs a ``failed`` event naming it, which :func:`parse_log` honours. So every log resumes to
exactly the state the operator saw. Derived results (the estimate, its uncertainty, the suggestion) are
logged too, as ``status`` / ``suggestion`` events, so ``touchreg replay`` can compare a re-run with other
settings against what the operator saw.

Settings (:mod:`.model`). :class:`SessionSettings` is frozen and checks every field on construction:
finite, within the range in :data:`LIMITS` (tolerances in mm and degrees, particle counts, noise in mm),
the error naming the field and the range.

Determinism. The filter after contacts ``c_0..c_t`` is a function of the settings and that sequence
only: the random generator of every filter update is seeded from ``(seed, contact or miss id)`` and that of
every suggestion from ``(seed, last contact or miss id, skips)``. So resuming reproduces the crashed session
exactly (same particles, same estimate), a rejected contact is removed by re-running the filter
without it, and undo pops a saved filter that equals the re-run.

Speculation. A filter update plus the next suggestion takes 5-50 ms at 3200 particles on two cores
(docs/performance.md), enough to notice in a confirm. The web app calls :meth:`Session.prepare` as soon
as the sensor *detects* a contact (the tip position at detection is what will be confirmed), in a worker
thread; when the operator confirms the same position, :meth:`Session.add_contact` commits the prepared
result in about a millisecond. A different position, or any other change in between, falls back to
computing it then.

Export (:mod:`.export`): the registration as JSON, written atomically; a failure names the path.
"""

from .actions import Session
from .export import ExportError, software_version, write_json
from .log import LOG_FORMAT, STATE_EVENTS, EventLog, LoggedState, done_events, parse_log, read_log
from .model import (
    LIMITS,
    ContactRecord,
    Derived,
    Limit,
    MissRecord,
    SessionError,
    SessionSettings,
    SettingsError,
    Suggestion,
    View,
    status_record,
)

__all__ = [
    "LIMITS", "LOG_FORMAT", "STATE_EVENTS", "ContactRecord", "Derived", "EventLog", "ExportError", "Limit",
    "LoggedState", "MissRecord", "Session", "SessionError", "SessionSettings", "SettingsError", "Suggestion", "View",
    "done_events", "parse_log", "read_log", "software_version", "status_record", "write_json",
]
