"""Trials through the robot cell's chain: ``touchreg table --hardware sim|fake-ur`` (paper Table I c).

A trial of :func:`touchreg.core.simulation.run_trial` normally makes each contact by ray casting and adding a
Gaussian draw (``--hardware none``). Here its world is the app's own cell instead, the one ``touchreg serve
--mode auto`` drives:

* ``sim``: :func:`touchreg.app.rig.simulated_rig` on a stepped clock — the simulated arm (finite speed,
  position noise), F/T sensor (spring contact, 100 Hz, 10–14 ms latency, noise, drifting bias) and contact
  detector, each touch a two-speed guarded move of the scripted operator's automatic mode: a descent
  (:meth:`touchreg.app.operator.ScriptedOperator.descend_at`), or with ``--approach normal|normal-wide`` a straight
  approach from the planned start along the planned direction (as
  :meth:`~touchreg.app.operator.ScriptedOperator.approach_along`);
* ``fake-ur``: the same through the real drivers — :func:`touchreg.app.rig.hardware_rig` with ``ur:fake``:
  the RTDE client and URScript motion of :mod:`touchreg.hardware.ur`, the UR wrist F/T through its driver,
  against :class:`touchreg.hardware.fake_ur.FakeURController` on loopback, in real time.

The hidden pose and the prior are :func:`touchreg.core.simulation.draw_world`'s for the trial's seed (the
same poses as the ``--hardware none`` table); the first contact is the guarded descent from above the true
first contact. The contact error is what the chain produces: the reported tip lies past the surface by the
detection delay times the fine speed plus ``F_on / k`` (:func:`touchreg.hardware.sim.expected_overtravel`).

Detection bias: **compensated**. The filter gets ``c - s a``: the reported tip moved back along the approach
``a`` by the travel the chain is known to add, ``s = F_on / k + v_fine (T/2 + (debounce - 1) T + latency +
jitter/2 + poll/2)`` (the sensor's rate and latency, the detector's threshold of that very approach, the
contact stiffness, cos θ = 1). Each record keeps the true signed distance of every contact before and after
(``contact_depth_raw``, ``contact_depth``; negative = inside the part).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter

import numpy as np

from ...core.simulation import Scenario, Touch, draw_world
from ...hardware.errors import HardwareError
from ...hardware.sim import SimSensorConfig, expected_overtravel
from ..session.model import force_direction

HARDWARE = ("none", "sim", "fake-ur")
DOWN = np.array([0.0, 0.0, -1.0])
# ur:fake's motion limit (the app's default is 100 mm/s: travel moves are the slow part of a real-time trial)
FAKE_UR_SPEC = "ur:fake?max_speed=250"


class CellWorld:
    """:class:`touchreg.core.simulation.World`'s interface over an app rig: the truth is the simulated part's,
    each automatic touch a guarded move of the scripted operator: a descent at the selected x-y, or the selected
    straight approach."""

    measures_force = True  # ``first_force``, ``last_force``: each contact's, from its guarded move's peak wrench

    def __init__(self, core_world, rig, operator, c0_measured: np.ndarray, compensate: bool = True) -> None:
        self.truth = core_world.truth
        self.c0_true = core_world.c0_true
        self.first_approach = DOWN.copy()
        self.rig, self.operator = rig, operator
        self.c0 = np.asarray(c0_measured, float)
        self.z_start = operator.auto_height(self.c0)
        self.first_start: np.ndarray | None = None  # where the first descent began (its free path)
        self._last = None  # the last touch's guarded-move result (its free path: start, free_travel)
        self.compensate = compensate
        self.depth_raw: list[float] = []
        self.depth: list[float] = []
        self.offsets: list[float] = []
        self.directions: list[list[float]] = []  # each contact's guarded-move direction (robot frame)
        self.failures: Counter = Counter()
        self.first_force: np.ndarray | None = None
        self.last_force: np.ndarray | None = None

    def offset(self, threshold: float) -> float:
        """``s``: the expected travel past the surface along the approach when the fine detector fires."""
        cfg = self.rig.guarded_config
        world = self.rig.world
        sensor = world.sensor_config
        hz = getattr(getattr(getattr(self.rig.arm, "conn", None), "config", None), "frequency", None)
        if hz is not None:  # a UR: the force arrives with each RTDE package, no transport latency modelled
            sensor = SimSensorConfig(rate_hz=float(hz), stiffness=sensor.stiffness, noise_force=sensor.noise_force,
                                     latency=0.0, latency_jitter=0.0)
        f_on = threshold if np.isfinite(threshold) else None
        return expected_overtravel(sensor, cfg.contact, cfg.fine_speed, cfg.poll_period, f_on=f_on)[0]

    def measured(self, res) -> np.ndarray:
        """The contact the filter gets from a guarded move's result (compensated, see the module docstring)."""
        c = np.asarray(res.position, float)
        s = self.offset(res.threshold) if self.compensate else 0.0
        out = c - s * np.asarray(res.direction, float)
        truth = self.rig.world.true_distance(np.stack([c, out]))
        self.depth_raw.append(float(truth[0]))
        self.depth.append(float(truth[1]))
        self.offsets.append(float(s))
        self.directions.append(np.asarray(res.direction, float).tolist())
        return out

    def touch(self, t: Touch) -> np.ndarray | None:
        self._last = self.last_force = None
        if t.start is not None and t.direction is not None:
            # --approach normal / normal-wide, as the app's automatic mode (ScriptedOperator.approach_along): to
            # the planned start (up to the automatic height, across, down), then a guarded move along the
            # direction, up to twice the part's diagonal (the start is APPROACH_STANDOFF of it out)
            start, direction = np.asarray(t.start, float), np.asarray(t.direction, float)
            workspace = self.rig.workspace
            if workspace is not None and not workspace.contains(start):
                self.failures["outside_workspace"] += 1  # the rig would refuse the move: the next suggestion
                return None
            self.operator.travel_to(start, z_safe=max(self.z_start, float(start[2])))
        elif t.xy_offset is not None:
            xy = self.c0[:2] + np.asarray(t.xy_offset, float)  # from the measured first contact, as the app does
            start, direction = np.array([xy[0], xy[1], self.z_start]), DOWN
            self.operator.travel_to(start, z_safe=self.z_start)
        else:
            raise ValueError("the cell runs the automatic mode (guarded approaches); human-guided touches need the "
                             "operator's approach, not modelled here")
        self.operator.stats.touches += 1
        try:
            res = self.rig.guarded(direction, max_travel=2.0 * self.operator.model.scale)
            self._last = res
        except HardwareError as exc:
            fault = self._recover(exc)
            if fault is None:
                raise
            self.failures[fault] += 1
            return None
        if not res.ok:
            self.failures[res.reason] += 1
            return None
        self.last_force = force_direction(res.peak_wrench)
        return self.measured(res)

    def _recover(self, exc: HardwareError) -> str | None:
        """A fault of the fake controller that ended a touch, handled as the operator would, and the trial goes on
        with the next touch: a protective stop (its force limit, after a stop that came late on a loaded machine) is
        unlocked as on the pendant; a motion program that ended short of its target (PROGRAM_STOPPED, seen on a
        retract at load 20) is cleared by the next command. Returns the fault's name, None for any other."""
        from ...hardware.ur import ArmState

        fake = getattr(getattr(self.rig, "fake_device", None), "fake", None)
        state = getattr(self.rig.arm, "state", None)
        if fake is None or state not in (ArmState.PROTECTIVE_STOP, ArmState.PROGRAM_STOPPED):
            return None
        if state is ArmState.PROGRAM_STOPPED:
            return "program_stopped"
        fake.unlock_protective_stop()
        deadline = time.monotonic() + 10.0
        while self.rig.arm.state is not ArmState.READY:
            if time.monotonic() > deadline:
                state = self.rig.arm.state.value
                raise HardwareError(f"the fake controller stayed in {state} after unlocking") from exc
            time.sleep(0.02)
        return "protective_stop"

    def approach(self, t: Touch) -> np.ndarray:
        return DOWN.copy() if t.direction is None else np.asarray(t.direction, float).copy()

    # The free paths of the touches, for the filter's free-space term (run_trial reads them after each touch): the
    # guarded move's own start, and for a move that found nothing the length it travelled free (None, so no path,
    # when the move did not run, ended pressed across its approach, or failed otherwise).
    def start(self, t: Touch) -> np.ndarray | None:
        r = self._last
        if r is None or r.start is None or not (r.ok or r.free_travel is not None):
            return None
        return np.asarray(r.start, float).copy()

    def miss_length(self, t: Touch) -> float:
        return float(self._last.free_travel)


class CellTrial:
    """One trial's cell: ``draw`` is :func:`run_trial`'s ``world_factory``; ``extra()`` the record's fields;
    ``close()`` stops the rig (and a fake controller)."""

    def __init__(self, hardware: str, seed: int, compensate: bool = True) -> None:
        if hardware not in HARDWARE[1:]:
            raise ValueError(f"unknown hardware {hardware!r}; choose from {', '.join(HARDWARE)}")
        self.hardware, self.seed, self.compensate = hardware, int(seed), compensate
        self.rig = None
        self.world: CellWorld | None = None

    def _rig(self, model, scenario: Scenario, core_world):
        from ..rig import hardware_rig, simulated_rig

        if self.hardware == "sim":  # the app's default box (up to the automatic start height)
            return simulated_rig(model, scenario, self.seed, realtime=False, core_world=core_world).start()
        rig = hardware_rig(FAKE_UR_SPEC, FAKE_UR_SPEC, realtime=True, model=model, scenario=scenario,
                           seed=self.seed, core_world=core_world).start()
        # coarse 10 mm/s as the fake cell's end-to-end test: the fake streams from this process, and under load a
        # stop 0.1 s late at 20 mm/s is 2 mm into the part (40 N, the detector's limit). Force data stale after 5 s
        # (the rig's deadline), not 2: at load 15 a worker at nice 10 saw a 2 s pause of the fake's stream.
        cfg = rig.guarded_config
        rig.guarded_config = dataclasses.replace(cfg, coarse_speed=10.0,
                                                 contact=dataclasses.replace(cfg.contact, stale_timeout=5.0))
        return rig

    def draw(self, model, scenario: Scenario, rng: np.random.Generator):
        from ..operator import ScriptedOperator

        if scenario.mode != "auto":
            raise ValueError("--hardware runs the automatic mode only (paper Table I c)")
        core_world, prior, _ = draw_world(model, scenario, rng)  # the hidden pose and prior of this seed
        self.rig = self._rig(model, scenario, core_world)
        op = ScriptedOperator(None, self.rig, seed=self.seed)
        # where to go back to for another try (the simulated arm's true position: reading its noisy one would draw
        # from the world's random stream and change the trial)
        start = np.asarray(getattr(self.rig.arm, "true_tip_position", self.rig.arm.tip_position)(), float)
        first_failures: Counter = Counter()
        for _ in range(3):  # a guarded move that aborted (a late stop under load: over-force) is tried again
            res = self.rig.guarded(DOWN, max_travel=3.0 * model.scale)
            if res.ok:
                break
            first_failures[res.reason] += 1
            self.rig.move_to(start, 50.0)
        else:
            raise RuntimeError(f"the first descent found no contact: {res.message}")
        self.world = CellWorld(core_world, self.rig, op, res.position, self.compensate)
        self.world.failures.update(first_failures)
        c0 = self.world.measured(res)
        self.world.c0 = c0
        self.world.first_start = None if res.start is None else np.asarray(res.start, float).copy()
        self.world.first_force = force_direction(res.peak_wrench)
        self.world.z_start = op.auto_height(c0)
        return self.world, prior, c0

    def extra(self) -> dict:
        w = self.world
        if w is None:
            return {"hardware": self.hardware}
        return {"hardware": self.hardware, "compensated": self.compensate, "contact_depth": w.depth,
                "contact_depth_raw": w.depth_raw, "contact_offset": w.offsets, "contact_direction": w.directions,
                "guarded_failures": dict(w.failures)}

    def close(self) -> None:
        if self.rig is not None:
            self.rig.stop()
            self.rig = None
