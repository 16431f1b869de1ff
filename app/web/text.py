"""What the panels say, as pure functions of the session's :class:`View` and the rig's state (markdown or
HTML strings; no server): testable on their own, and the one place to change a wording."""

from __future__ import annotations

import numpy as np

from ...core.noise import pooled_noise_of
from ...hardware.wrench import SensorState
from ..session import View

FAULT_STATES = (SensorState.DISCONNECTED, SensorState.STALLED, SensorState.ERROR)

LEGEND = ("<div style='font-size:0.8em;color:#555'>"
          "<span style='color:#1e5ae6'>▮</span> particles (probe axis; opacity = weight) · "
          "<span style='color:#14be3c'>●</span> candidate touches · "
          "<span style='color:#ffb000'>●</span> suggested touch · "
          "<span style='color:#28b450'>●</span>→<span style='color:#dc2828'>●</span> contacts by residual"
          "</div>")

OPERATOR = "🟢 **This tab is the operator** (commands the registration)."
WATCHING = "👁 **Watching** — another tab is in control."

# contact state -> (badge colour, text)
BADGES = {"free": ("#2f9e44", "free"), "touching": ("#f08c00", "touching"),
          "contact detected": ("#d9480f", "contact detected"), "biasing": ("#868e96", "taring…"),
          "over-force": ("#c92a2a", "over-force — back off"), "sensor fault": ("#c92a2a", "sensor fault")}


def fmt(v, digits: int = 2) -> str:
    """``(x, y, z)`` with ``digits`` decimals."""
    return "(" + ", ".join(f"{x:.{digits}f}" for x in np.asarray(v, float)) + ")"


def instructions(v: View, *, busy: str | None, indicated: np.ndarray | None, can_move: bool) -> str:
    """The next step for the operator, in one short markdown block."""
    if busy:
        return f"**{busy}…**"
    if v.phase == "empty":
        return "Load a mesh (Session ▸ Load mesh)."
    if v.phase == "ready":
        if v.settings.mode == "auto":
            return "**Automatic mode.** Press *Mode ▸ Run automatic registration*."
        steps = ["1. Touch the part anywhere: jog the probe until the contact state shows **contact detected**"
                 + (" (or press *Descend until contact*)." if can_move else "."),
                 "2. **Click that spot on the part** in the 3D view.", "3. Press **Start**."]
        if indicated is not None:
            steps[1] = f"2. Indicated point {fmt(indicated, 1)} ✓ (click again to change it)."
        return "\n".join(steps)
    if v.phase == "converged":
        return "**Registered ✓** — the registration is within tolerance. Export it (Session ▸ Export)."
    sug = v.suggestion
    where = "" if sug is None else f" at {fmt(sug.point, 1)}"
    return (f"Touch the **yellow region**{where}, approaching along the orange arrow; then **Confirm contact** "
            "when the state shows *contact detected*.")


def status(v: View, holes: list[dict]) -> str:
    """The filter's state: contacts, uncertainty, convergence, warnings; once converged the transform and
    the validation holes (``holes``: :meth:`Session.holes_in_robot`)."""
    d = v.derived
    if d is None:
        return "No registration yet."
    u, s = d.uncertainty, v.settings
    lines = [
        f"**Contacts** {v.n_contacts}"
        + (f" · **no contact** {len(v.misses)} (free space{'' if s.free_space else ', not used'})" if v.misses else "")
        + (f" · **force normal** {sum(c.force_direction() is not None for c in v.contacts)} (μ {s.friction:g})"
           if s.force_normal else "")
        + f" · **particles** {v.n_particles} · **mode** {s.mode} · **selection** {s.method}",
        f"**95% position radius** {u.translation_95:.3f} · **95% rotation** {u.rotation_95_deg:.2f}° · "
        f"**angle std** {u.angle_std_deg:.2f}°",
        f"**P(error ≤ {u.tol_translation:g}, ≤ {u.tol_rotation_deg:g}°)** {u.p_within:.3f} — "
        + ("**converged ✓**" if u.converged else "not converged"),
    ]
    if len(d.residuals.distance) > 6:  # (6 pose parameters: fewer residuals than that say nothing about the noise)
        own = pooled_noise_of([d.residuals.distance])
        lines.append(f"**contact residuals** {own.sigma:.3f} rms over {own.n_contacts} contacts, 6 fitted (the "
                     f"model's noise {s.model_sigma:.3f}; `touchreg cell-noise` pools a cell's "
                     "exports)")
    if u.residual_noise is not None:
        rn = u.residual_noise
        model_sigma = s.model_sigma
        wider = not np.isclose(rn.working_sigma, model_sigma)
        # (the rule narrows the filter's posterior at most to this noise: FilterConfig.residual_noise_min_ratio)
        narrowest = s.noise_min_ratio * rn.working_sigma
        # ... and, while the residuals read cleaner than the filter's noise, widens it at most to this one
        widest = max(s.noise_clean_max_ratio, s.noise_min_ratio) * rn.working_sigma
        lines.append(f"**contact noise** {rn.scale:.3f} (90%: {rn.quantile(0.05):.3f}–{rn.quantile(0.95):.3f}) from "
                     f"{rn.n_residuals} residuals and the {'cell' if s.noise_prior_sigma else 'model'}'s "
                     f"{rn.model_sigma:.3f} worth {rn.prior_dof:g}: the stopping rule allows for it"
                     + (f" down to {narrowest:.3f} (its floor)" if rn.scale < narrowest else "")
                     + (f", up to {widest:.3f} (cleaner than the filter's noise)" if u.noise_capped else "")
                     + (f"; the contacts were noisier than the model, so the filter re-ran at {rn.working_sigma:.3f}"
                        if wider else ""))
    if d.noise is not None:
        lines.append(f"**contact noise** {d.noise['sigma_mean']:.3f} ± {d.noise['sigma_std']:.3f} (learned; the "
                     f"model's {s.model_sigma:.3f})")
    if u.fit_blocks:
        lines.append(f"⚠ **the contacts fit the estimate worse than the model's noise allows** (residuals "
                     f"{u.fit_rms:.3f} rms against {s.model_sigma:.3f}, p = "
                     f"{u.fit_p_value:.2g}): a wrong pose, or contacts noisier than the model. It will not declare "
                     "convergence: keep touching, check the part's fixture and the probe, or measure the cell's "
                     "noise (`touchreg cell-noise`).")
    elif not u.consistent:
        lines.append(f"⚠ **{u.n_outliers} contacts are explained only as outliers** (p = "
                     f"{u.outlier_p_value:.2g}): the filter may have locked onto a wrong pose and will "
                     "not declare convergence. Reject contacts that were not on the part, or keep touching.")
    if v.rejected:
        lines.append("Rejected: " + ", ".join(f"#{c.id}" for c in v.rejected))
    if v.converged:
        T = d.estimate.T_robot_object
        lines.append("**T_robot_object**\n```\n" + "\n".join(" ".join(f"{x:9.3f}" for x in row) for row in T)
                     + "\n```")
        if holes:
            lines.append("**Validation holes (robot frame)**\n" + "\n".join(
                f"- {h['name']}: {fmt(h['robot'], 2)}" for h in holes))
    return "\n\n".join(lines)


def progress(v: View) -> tuple[float, str]:
    """(percent, colour) of the progress bar: P(within tolerance) against the confidence asked for."""
    if v.derived is None:
        return 0.0, "blue"
    u = v.derived.uncertainty
    return float(100.0 * min(1.0, u.p_within / max(v.settings.confidence, 1e-9))), "green" if u.converged else "blue"


def contact_badge(st) -> str:
    """HTML: the contact state as a coloured badge, one line under it (the threshold or where the contact
    was detected: always one line, so the panel below does not jump), and a sensor fault if any."""
    col, text = BADGES.get(st.contact, ("#868e96", st.contact))
    err = ""
    if st.sensor_state in FAULT_STATES or st.sensor_error:
        err = (f"<div style='color:#c92a2a;font-weight:600'>Sensor {st.sensor_state.value}: "
               f"{st.sensor_error or ''}<br>Contacts so far are kept.</div>")
    pend = f"<div>threshold {st.threshold:.2f} N</div>" if np.isfinite(st.threshold) else "<div>&nbsp;</div>"
    if st.pending is not None and st.pending.position is not None:
        pend = f"<div>detected at robot {fmt(st.pending.position, 2)}</div>"
    elif st.pending is not None:
        pend = "<div>type the tip position from the pendant (Probe ▸ Set tip position)</div>"
    return (f"<div style='font-size:1.05em'>Contact: <span style='background:{col};color:white;"
            f"padding:2px 8px;border-radius:6px;font-weight:600'>{text}</span></div>{pend}{err}")


def force(st) -> str:
    """The bias-subtracted wrench, |F| and the sensor's state and rate."""
    w = st.wrench
    if w is None:
        return f"no data yet ({st.sensor_state.value})"
    return (f"F = ({w[0]:+6.2f}, {w[1]:+6.2f}, {w[2]:+6.2f}) N · |F| = **{st.signal:.2f} N**"
            f"  \nτ = ({w[3]:+.3f}, {w[4]:+.3f}, {w[5]:+.3f}) N·m · {st.sensor_state.value} {st.rate_hz:.0f} Hz")


def probe(st, estimate, can_move: bool) -> str:
    """The tip in robot and (by the estimate) object coordinates and the motion state: always three lines
    (a steady layout: the buttons below must not move while the probe does)."""
    if st.tip is None:
        robot = "Tip (robot): not known yet" + ("" if can_move else " — type it from the pendant")
    else:
        robot = f"Tip (robot) {fmt(st.tip, 2)}"
    if estimate is not None and st.tip is not None:
        obj = f"Tip (object, by the estimate) {fmt(estimate.to_object(st.tip), 2)}"
    else:
        obj = "Tip (object): known once started"
    state = f"*{st.busy}…*" if st.busy else ("*moving…*" if st.moving else "idle")
    return f"{robot}  \n{obj}  \n{state}"


def hole_label(h: dict) -> str:
    return f"{h['name']} robot {fmt(h['robot'], 1)}"
