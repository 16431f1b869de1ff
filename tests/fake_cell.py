"""What a registration on the fake UR cell must show, for the driver's and the web app's end-to-end tests."""

from __future__ import annotations

import numpy as np
from touchreg.core.estimate import true_errors


def assert_registered(view, rig, model) -> tuple[float, float, np.ndarray]:
    """Converged, within 1 mm / 1 deg of the fake's hidden pose, every contact a ball centre on the true surface
    (within the detection travel and the approach angle), no protocol error on the fake. Returns the true errors
    and the contacts' signed distances."""
    assert view.converged, f"not converged after {view.n_contacts} contacts"
    T = rig.world.T_robot_object
    R = T[:3, :3].T
    et, er = true_errors(view.estimate, R, -R @ T[:3, 3], model.reference_point)
    assert et <= 1.0 and er <= 1.0, (et, er)
    d = rig.world.true_distance(np.array([c.position for c in view.contacts]))
    assert np.all(np.abs(d) < 0.5), d
    assert rig.fake_device.fake.errors == []
    return et, er, d
