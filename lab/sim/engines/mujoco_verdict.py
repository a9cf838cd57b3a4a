"""The MuJoCo engine's per-step ground reaction and its physics verdict.

:func:`step_monitor` gives the CoP (relative to the ankle), normal and tangential
force of every step: on a free foot from the constraint force on the foot's joints
(:mod:`lab.sim.engines.mujoco_world`), on a welded foot from Eqs. (4)-(5) of the
joint torques, as the lab engine computes them.

:func:`physics_verdict` says what happened, in this order of precedence at equal
times: ``falling`` (a joint past ``max_joint_rad``, the torso past horizontal, a link
touching the ground, or not back at upright rest by the end), ``tipping`` (the foot's
pitch past ``Contact.max_foot_pitch_rad``, or the foot not flat and still at the end),
``sliding`` (the ankle moved more than ``Contact.max_slip_m``); ``simulator`` (MuJoCo
broke down) unless one of them came first.  A trial stopped early at the rule's failure
(``stop_on_failure``) is judged on what was simulated: nothing physical failed by then is
``None`` with the detail "not judged".  Flat: both sole
corners on the ground and ``|pitch| <= FLAT_RAD``; still: the foot's speeds within
``STILL_MPS`` and the criteria's ``rest_rate_rads``.  A corner is on the ground while
it is less than ``LIFT_M`` above the floor.
"""

from __future__ import annotations

import math

import numpy as np

from lab.sim import rollout

FLAT_RAD = 0.01  # [rad] a flat foot at the end: 2 mm of heel or toe lift on a 0.2 m foot
STILL_MPS = 0.01  # [m/s] a still foot at the end
# [m] a sole corner has left the ground when it is this far above the floor: the
# contact's own penetration is microns, and a clamped controller holding the CoP at an
# edge unloads the other corner without rolling the foot (0.005 rad on a 0.2 m foot)
LIFT_M = 1e-3


def step_monitor(world, j0: int, j1: int):
    """(cop [m], f_normal [N], f_tangent [N]) of steps ``j0..j1`` (inclusive)."""
    if world.welded:
        model, W, at, fx = world.channels
        steps = np.arange(j0, j1 + 1)
        off = world.off
        x = np.hstack([world.Q[steps, off:], world.V[steps, off:]]).T
        fxx = np.hstack([fx, fx[:, -1:]])[:, steps]
        _, _, out_fn = rollout.plant(model, world.dt, W.shape[1])
        outputs = rollout.mapped(out_fn, len(steps), model, ("mujoco_out", world.dt, W.shape[1]))
        cop, fn, ft, _ = outputs(x, world.T[steps].T, fxx, W, at)
        return tuple(np.array(o).ravel() for o in (cop, fn, ft))
    Q, F = world.Q[j0 : j1 + 1], world.F[j0 : j1 + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        cop = ((-world.h - Q[:, 1]) * F[:, 0] - F[:, 2]) / F[:, 1]
    return cop, F[:, 1].copy(), F[:, 0].copy()


def _first(mask: np.ndarray, times: np.ndarray):
    return float(times[np.argmax(mask)]) if mask.any() else None


def physics_verdict(world, criteria, contact, k: int, j_end: int) -> dict:
    """``{"physics": {...}, "first_roll_s", "max_foot_pitch_rad", "max_slip_m",
    "per_record": {info arrays}}`` over the steps simulated (``0..j_end``)."""
    dt, off = world.dt, world.off
    Q, V = world.Q[: j_end + 1], world.V[: j_end + 1]
    t = np.arange(j_end + 1) * dt
    n_rec = world.n_steps // k + 1
    rec_steps = np.arange(n_rec) * k
    rec_t = rec_steps * dt
    ok = rec_steps <= j_end
    q = world.Q[rec_steps, off:]
    events: dict[str, tuple[float, str]] = {}

    def event(kind, time, detail):
        if time is not None and (kind not in events or time < events[kind][0]):
            events[kind] = (time, detail)

    if world.welded:
        pitch = np.zeros(j_end + 1)
        slip = np.zeros(j_end + 1)
        lift = None
        touch = np.ones((2, j_end + 1), dtype=bool)
    else:
        pitch = Q[:, 2]
        slip = Q[:, 0] - Q[0, 0]
        lift = Q[:, 1] - Q[0, 1]  # the ankle's rise
        heel, toe = criteria.foot_m
        h = contact.ankle_height_m
        touch = np.array(
            [Q[:, 1] - xc * np.sin(pitch) - h * np.cos(pitch) <= LIFT_M - h for xc in (heel, toe)]
        )
    with np.errstate(invalid="ignore"):
        absolute = q.sum(axis=1) + (0.0 if world.welded else world.Q[rec_steps, 2])
        joint = (np.abs(q) > criteria.max_joint_rad).any(axis=1)
        for why, mask in (
            (f"a joint past {criteria.max_joint_rad:g} rad", joint),
            ("the torso past horizontal", np.abs(absolute) >= math.pi / 2),
            ("a link on the ground", world.rec["link_touch"]),
        ):
            event("falling", _first(ok & mask, rec_t), why)
        tip = np.abs(pitch) > contact.max_foot_pitch_rad
        event("tipping", _first(tip, t), f"foot pitch past {contact.max_foot_pitch_rad:g} rad")
        slide = np.abs(slip) > contact.max_slip_m
        event("sliding", _first(slide, t), f"foot slid more than {contact.max_slip_m:g} m")
    end = j_end * dt
    stopped = world.bad_step is None and j_end < world.n_steps  # stop_on_failure
    if stopped and not events:  # never a recovery: the end was not seen
        events["stopped"] = (end, "not judged: the trial stopped at the rule's failure")
    if world.bad_step is None and not events:
        qe, ve = world.Q[j_end, off:], world.V[j_end, off:]
        if np.abs(qe).max() > criteria.rest_angle_rad or np.abs(ve).max() > criteria.rest_rate_rads:
            event("falling", end, "not back at upright rest by t_final")
        elif not world.welded and not (
            touch[:, -1].all()
            and abs(pitch[-1]) <= FLAT_RAD
            and np.abs(V[-1, :2]).max() <= STILL_MPS
            and abs(V[-1, 2]) <= criteria.rest_rate_rads
        ):
            event("tipping", end, "the foot not flat and still by t_final")
    if world.bad_step is not None:  # what failed before the breakdown stands
        t_bad = world.bad_step * dt
        events = {e: v for e, v in events.items() if v[0] < t_bad}
        events["simulator"] = (t_bad, "MuJoCo instability (bad qacc, qpos, qvel)")
    order = ("falling", "tipping", "sliding", "simulator", "stopped")
    kind = min(events, key=lambda e: (events[e][0], order.index(e))) if events else None
    time, detail = events[kind] if kind else (None, "")
    rolled = ~touch.all(axis=0)
    rs = np.minimum(rec_steps, j_end)
    nan_after = np.where(ok, 1.0, np.nan)
    return {
        "physics": {
            "failure": kind,
            "failure_time": time if kind else None,
            "detail": detail,
        },
        "first_roll_s": _first(rolled, t),
        "max_foot_pitch_rad": float(np.nanmax(np.abs(pitch))),
        "max_slip_m": float(np.nanmax(np.abs(slip))),
        "per_record": {
            "foot_pitch_rad": pitch[rs] * nan_after,
            "foot_slip_m": slip[rs] * nan_after,
            "foot_lift_m": (lift[rs] if lift is not None else np.zeros(len(rs))) * nan_after,
            "heel_contact": touch[0, rs] * nan_after,
            "toe_contact": touch[1, rs] * nan_after,
        },
    }
