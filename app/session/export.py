"""The registration as a JSON document, written atomically, and every failure to write it reported.

``x_robot = T_robot_object @ [x_object, 1]``; lengths in mesh units. The file appears whole or not at
all: it is written to a temporary file in the target's directory, fsynced and renamed over the target.
A failed export leaves neither the target changed nor the temporary file behind, and its message names
the path it tried to write.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ...core.force_normal import contact_angles
from ...core.geometry import FEATURE_NAMES
from .log import LOG_FORMAT, fsync_dir, json_default
from .model import ContactRecord, Derived, MissRecord, SessionError, SessionSettings, floats


class ExportError(SessionError):
    """The registration could not be written where asked; the message names the path and the reason."""


def write_json(data: dict, path: str | Path) -> Path:
    """Write ``data`` to ``path`` atomically (module docstring). Raises :class:`ExportError`."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise ExportError(f"cannot export to {path}: it is a directory; give a file name, "
                          f"e.g. {path / 'registration.json'}")
    text = json.dumps(data, indent=1, default=json_default) + "\n"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"cannot export to {path}: cannot create its directory {path.parent}: "
                          f"{exc.strerror or exc}") from exc
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
        fsync_dir(path.parent)
    except OSError as exc:
        raise ExportError(f"cannot export to {path}: {exc.strerror or exc}") from exc
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return path


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("touchreg")
    except Exception:  # pragma: no cover - not installed (running from a checkout)
        return "unknown"


def force_angles_deg(model, est, contacts: list[ContactRecord]) -> np.ndarray:
    """(K,) degrees between each contact's force direction (:meth:`ContactRecord.force_direction`) and the outward
    normal of the surface its ball centre is closest to under the estimate ``est``; NaN where it has none."""
    out = np.full(len(contacts), np.nan)
    known = [(i, f) for i, c in enumerate(contacts) if (f := c.force_direction()) is not None]
    if known:
        idx = [i for i, _ in known]
        pos = np.array([contacts[i].position for i in idx])
        c0 = pos[0]
        theta = contact_angles(model, est.to_object(c0)[None], est.rotation[None], c0, pos,
                               np.array([f for _, f in known]))
        out[idx] = np.degrees(theta[0])
    return out


def document(settings: SessionSettings, derived: Derived, contacts: list[ContactRecord],
             rejected: list[ContactRecord], indicated_point, mesh_spec: str | None, model, holes: list[dict],
             log_path: Path | None, misses: list[MissRecord] = ()) -> dict:
    """The export document of a registration state (what ``Session.export`` writes)."""
    u, est, res = derived.uncertainty, derived.estimate, derived.residuals
    angles = force_angles_deg(model, est, contacts)
    rows = []
    for i, c in enumerate(contacts):
        rows.append({**c.to_json(), "position_object": floats(est.to_object(c.position)),
                     "residual": float(res.distance[i]), "residual_sigma": float(res.normalized[i]),
                     "outlier": bool(res.outlier[i]), "nearest_feature": FEATURE_NAMES[int(res.feature[i])],
                     # the force direction's angle to the normal of the surface at the contact under the estimate
                     # (None: no direction): what `touchreg cell-noise` sets the friction cone from
                     "force_angle_deg": None if np.isnan(angles[i]) else float(angles[i])})
    out = {
        "software": {"name": "touchreg", "version": software_version(), "log_format": LOG_FORMAT},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "object": {"spec": mesh_spec, "faces": int(model.n_faces), "reference_point": floats(model.reference_point)},
        "T_robot_object": est.T_robot_object.tolist(),
        "convention": "x_robot = T_robot_object @ [x_object, 1]; lengths in mesh units",
        "uncertainty": {"translation_95": u.translation_95, "rotation_95_deg": u.rotation_95_deg,
                        "p_within_tolerance": u.p_within, "converged": u.converged,
                        "tol_translation": u.tol_translation, "tol_rotation_deg": u.tol_rotation_deg,
                        "angle_std_deg": u.angle_std_deg, "confidence": settings.confidence,
                        "n_outliers": u.n_outliers, "outlier_p_value": u.outlier_p_value,
                        "consistent": u.consistent, "fit_p_value": u.fit_p_value, "fit_rms": u.fit_rms,
                        # the contacts' noise the rule marginalized out (noise model "scaled"), else None
                        "residual_noise": None if u.residual_noise is None else u.residual_noise.to_dict(),
                        "noise_capped": u.noise_capped},
        # the learned contact noise: sigma per hypothesis, its posterior, mean and spread (None: a fixed model)
        "noise": derived.noise,
        "contacts": rows,
        "rejected_contacts": [c.to_json() for c in rejected],
        # guarded moves that found nothing (robot frame): free space the filter used when settings.free_space
        "misses": [m.to_json() for m in misses],
        "indicated_point": None if indicated_point is None else floats(indicated_point),
        "settings": {**settings.to_dict(), "filter": settings.filter_config().to_dict()},
        "log": None if log_path is None else str(log_path),
    }
    if holes:
        out["validation_holes"] = [{"name": h["name"], "object": floats(h["object"]), "robot": floats(h["robot"])}
                                   for h in holes]
    return out
