"""Studies ``paper-fig13-14`` and ``paper-fig15`` (Section V): the 3-link biped of
Table III tracks a double pendulum balanced by the CoP regulator.

Written as Python functions because the TOML schema (:mod:`lab.engine.study`) has
no key for a starting posture other than upright rest, no recovery judgement other
than "back at upright rest", and no way to hand the simulated push to a controller
(see the README's "Model tracking" section).  The engine runs them as it runs the
TOML studies (:mod:`lab.engine.python_study`): one stored case per study, calling
:func:`run`, tabulated in :data:`COLUMNS` order.

* ``paper-fig13-14``: 17 N s impulse at the middle of the torso (Figs. 13, 14).
* ``paper-fig15``: 100 N for 0.1 s at the middle of the torso (Fig. 15).

Each trial starts from :func:`controllers.tracking.bent_knee_posture` (knee bent so
the ankle-hip distance is the model's ``L1m``; hip over the ankle; torso vertical)
at rest.  That is not upright rest, so the failure criteria are the lab's with two
changes, both stated in :func:`criteria`: the CoP may leave the foot (so the
transient can be observed and measured rather than cut off), and recovery is judged
as the CM ending over the ankle with the robot at rest (Eq. 14's promise), not as
the angles returning to zero.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd

import controllers
from controllers.tracking import OBSERVE_FOOT_M, bent_knee_posture
from lab.core.disturbances import Impulse, Push
from lab.core.failure import FailureCriteria
from lab.core.models import build_model, planar_biped
from lab.core.params import TABLE_III, ChainParams, Link
from lab.sim.simulate import simulate

FOOT_M = (-0.1, 0.1)  # [m] the paper's CoP interval (Section III), also the robot's
T_FINAL_S = 5.0  # [s] the lab's standard trial; the CM is within 0.1 mm by then
CM_TOL_M = 1e-3  # [m] "CM over the ankle" at t_final (the paper's plots resolve ~1 cm)
REST_TOL_RADPS = 1e-2  # [rad/s] "at rest" at t_final
ROBOT_INERTIAS = ("table", "table_about_joint", "rod")
POINTS = ("hip_x", "hip_z", "head_x", "head_z")
MODEL = "planar_biped"  # the robot's builder (lab.core.models): the reports draw it
# The keys of metrics(), in table order (lab.engine.python_study builds the table).
COLUMNS = (
    "failure",
    "e_max_m",
    "e_rms_m",
    *(f"e_{p}_max_m" for p in POINTS),
    "cop_robot_min_m",
    "cop_robot_max_m",
    "cop_model_min_m",
    "cop_model_max_m",
    "cop_dev_max_m",
    "cop_dev_rms_m",
    "cop_dev_final_m",
    "cop_out_max_m",
    "cop_out_s",
    "cop_out_first_s",
    "cop_out_last_s",
    "tip_angular_impulse_Nms",
    "tip_angle_max_deg",
    "heel_lift_mm",
    "tip_lifted_s",
    "knee_min_rad",
    "knee_max_rad",
    "com_initial_m",
    "com_final_m",
    "model_com_final_m",
    "v_final_max_radps",
    "cm_offset_m",
    "recovered",
)

STUDIES = {
    "paper-fig13-14": dict(
        title="Model tracking: 17 N s impulse (Figs. 13, 14)",
        disturbance=Impulse(17.0),
    ),
    "paper-fig15": dict(
        title="Model tracking: 100 N for 0.1 s (Fig. 15)",
        disturbance=Push(100.0, 0.1),
    ),
}


def robot_model(inertia: str = "table"):
    """The Table III biped.  ``"table"``: Table III's inertias about each link's centre
    of mass (the lab's reading, :func:`lab.planar_biped`).  ``"table_about_joint"``:
    about the link's base joint, moved to the (mid-link) centre of mass by the
    parallel-axis theorem; this reading gives the tibia and femur radii of gyration of
    0.36 L, which mass confined to the link can have, where the first reading's 0.61 L
    exceeds the 0.5 L of all mass at the link's ends.  ``"rod"``: uniform rods."""
    if inertia not in ROBOT_INERTIAS:
        raise ValueError(f"inertia = {inertia!r} is not allowed: choose one of {ROBOT_INERTIAS}")
    if inertia != "table_about_joint":
        return planar_biped(inertia=inertia)
    links = tuple(Link(m, L, 0.5, I - m * (L / 2) ** 2, name=name) for name, m, L, I in TABLE_III)
    return build_model(ChainParams(links=links, name="planar_biped_about_joint"))


def criteria(foot_m=OBSERVE_FOOT_M) -> FailureCriteria:
    """The lab's criteria, with the CoP bound widened to ``foot_m`` so an excursion
    beyond the real foot is measured (by :func:`metrics`) instead of ending the trial,
    and the upright-rest check relaxed to the fall bound (the bent knee is -0.64 rad
    for good); recovery is judged by :func:`metrics` from the CM instead."""
    base = FailureCriteria()
    return replace(base, foot_m=tuple(foot_m), rest_angle_rad=base.max_joint_rad)


def make_controller(robot, disturbance, reaches_model: bool = True, **params):
    """The tracking controller for ``robot``; the push also acts on the model when
    ``reaches_model`` (the paper's Fig. 14 shows the model responding to it)."""
    return controllers.make(
        "tracking", robot, model_disturbance=disturbance if reaches_model else None, **params
    )


def cm_offset_m(ctrl, x0) -> float:
    """[m] robot CM minus model CM at the fit: the bent legs' CM lies ahead of the
    model's ankle-hip line, by this much in the whole-body CM."""
    qm, _ = ctrl.fit(x0)
    return float(ctrl.model.com(x0[: ctrl.model.nq])[0] - ctrl.tracked.com(qm)[0])


def trial(
    disturbance,
    reaches_model: bool = True,
    robot_inertia: str = "table",
    model_inertia: str = "fitted",
    shift_model_foot: bool = False,
    hip_x_m: float = 0.0,
    t_final: float = T_FINAL_S,
    dt: float = 1e-4,
    **params,
):
    """One tracking trial -> (trajectory, controller, x0).  ``shift_model_foot`` (not
    in the paper) moves the model's CoP limits by :func:`cm_offset_m`, so that the
    robot's CoP, which sits that far ahead of the model's, keeps inside the foot.
    ``hip_x_m``: the start posture's hip position ahead of the ankle
    (:func:`controllers.tracking.bent_knee_posture`; the leg inertia is lumped there)."""
    robot = robot_model(robot_inertia)
    x0 = bent_knee_posture(robot.params, hip_x_m=hip_x_m)
    params = {"model_inertia": model_inertia, "fit_posture": x0, **params}
    ctrl = make_controller(robot, disturbance, reaches_model, **params)
    if shift_model_foot:
        off = cm_offset_m(ctrl, x0)
        foot = (FOOT_M[0] - off, FOOT_M[1] - off)
        ctrl = make_controller(robot, disturbance, reaches_model, foot_m=foot, **params)
    tr = simulate(robot, ctrl, disturbance, t_final=t_final, dt=dt, x0=x0, criteria=criteria())
    return tr, ctrl, x0


def _toe_inertia(robot, q, edge_m: float) -> float:
    """[kg m^2] the robot's inertia about the foot's edge (x = edge_m, z = 0) at q."""
    P = robot.joints(q)
    total = 0.0
    for i, link in enumerate(robot.params.links):
        c = P[:, i] + link.com_frac * (P[:, i + 1] - P[:, i])
        total += link.inertia + link.mass_kg * ((c[0] - edge_m) ** 2 + c[1] ** 2)
    return total


def tip_estimate(t, cop, f_normal, edge_m, inertia_kgm2, toe=True) -> dict:
    """How far a real foot would pivot on its edge: a frozen-posture estimate.

    While the commanded CoP lies beyond the edge, the ground cannot supply the part
    ``F_n * (distance beyond)`` of the ankle moment; robot and foot then pivot on the
    edge as one rigid body (inertia ``inertia_kgm2`` about the edge), and once the CoP
    comes back inside, the same expression (now negative) brings the foot down:
    ``I theta'' = F_n (x_CoP - edge)`` (sign flipped for the heel), ``theta >= 0``.
    It ignores how pivoting changes the robot's own dynamics, so it says whether
    and roughly how much the foot tips, not what would follow."""
    s = 1.0 if toe else -1.0
    theta, omega, peak, lifted = 0.0, 0.0, 0.0, 0.0
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        moment = s * f_normal[k] * (cop[k] - edge_m)
        if theta > 0.0 or moment > 0.0:
            omega += h * moment / inertia_kgm2
            theta += h * omega
            if theta <= 0.0:
                theta, omega = 0.0, 0.0
            else:
                lifted += h
            peak = max(peak, theta)
    return {"angle_max_rad": peak, "lifted_s": lifted}


def metrics(tr, ctrl, x0, foot_m=FOOT_M) -> dict:
    """Numbers for one tracking trial, unit-suffixed.

    * ``e_max_m`` / ``e_rms_m``: largest / RMS tracking error ``|P_m - P_r|`` over
      the four operating-point coordinates; per coordinate in ``e_<point>_max_m``.
    * ``cop_dev_max_m``, ``cop_dev_rms_m``: robot CoP minus model CoP;
      ``cop_dev_final_m`` its value at the end (the bent legs' static offset).
    * ``cop_out_max_m``: the farthest the robot's CoP goes beyond the foot, over
      every simulation step; ``cop_out_s``: the time it spends beyond (recorded
      intervals whose per-step extreme is beyond), first and last instants.
    * ``tip_angular_impulse_Nms``: ``int F_n * (distance beyond the edge) dt``, the
      moment about the edge the ground could not supply.  ``tip_angle_max_deg``,
      ``heel_lift_mm`` (that angle times the foot's length) and ``tip_lifted_s``:
      how a real foot would pivot on that edge, by :func:`tip_estimate`.
    * ``com_final_m``, ``v_final_max_radps``, ``recovered`` (no failure, CM within
      ``CM_TOL_M`` of the ankle and every rate within ``REST_TOL_RADPS`` at the end).
    """
    info = tr.info
    lo, hi = foot_m
    e = np.stack([info[f"e_{p}_m"] for p in POINTS], axis=1)
    dev = tr.cop - info["model_cop_m"]
    over = np.maximum(tr.monitor["cop_max"] - hi, lo - tr.monitor["cop_min"])
    dt_rec = float(tr.t[1] - tr.t[0])
    out_k = np.flatnonzero(over > 0)
    beyond = np.maximum(np.maximum(tr.cop - hi, lo - tr.cop), 0.0)
    H = float(np.trapezoid(tr.f_normal * beyond, tr.t))
    n = tr.q.shape[1]
    toe = (tr.cop.max() - hi) >= (lo - tr.cop.min())
    edge = hi if toe else lo
    I_edge = _toe_inertia(ctrl.model, x0[:n], edge)
    lift = tip_estimate(tr.t, tr.cop, tr.f_normal, edge, I_edge, toe)
    out = {
        "failure": tr.failure or "",
        "e_max_m": float(np.abs(e).max()),
        "e_rms_m": float(np.sqrt((e**2).mean())),
        **{f"e_{p}_max_m": float(np.abs(e[:, i]).max()) for i, p in enumerate(POINTS)},
        "cop_robot_min_m": float(tr.monitor["cop_min"].min()),
        "cop_robot_max_m": float(tr.monitor["cop_max"].max()),
        "cop_model_min_m": float(info["model_cop_m"].min()),
        "cop_model_max_m": float(info["model_cop_m"].max()),
        "cop_dev_max_m": float(np.abs(dev).max()),
        "cop_dev_rms_m": float(np.sqrt((dev**2).mean())),
        "cop_dev_final_m": float(dev[-1]),
        "cop_out_max_m": float(max(over.max(), 0.0)),
        "cop_out_s": float(out_k.size * dt_rec),
        "cop_out_first_s": float(tr.t[out_k[0]]) if out_k.size else math.nan,
        "cop_out_last_s": float(tr.t[out_k[-1] + 1]) if out_k.size else math.nan,
        "tip_angular_impulse_Nms": H,
        "tip_angle_max_deg": float(np.degrees(lift["angle_max_rad"])),
        "heel_lift_mm": float(1e3 * lift["angle_max_rad"] * (hi - lo)),
        "tip_lifted_s": lift["lifted_s"],
        "knee_min_rad": float(tr.q[:, 1].min()),
        "knee_max_rad": float(tr.q[:, 1].max()),
        "com_initial_m": float(tr.com[0, 0]),
        "com_final_m": float(tr.com[-1, 0]),
        "model_com_final_m": float(info["model_com_x_m"][-1]),
        "v_final_max_radps": float(np.abs(tr.v[-1]).max()),
        "cm_offset_m": cm_offset_m(ctrl, x0),
    }
    out["recovered"] = bool(
        not tr.failure
        and abs(out["com_final_m"]) < CM_TOL_M
        and out["v_final_max_radps"] < REST_TOL_RADPS
    )
    return out


def run(name: str, **variant) -> dict:
    """Run study ``name`` (``paper-fig13-14`` or ``paper-fig15``) with the paper's
    reading (push reaches the model, Table III inertias about the CoMs, fitted model
    inertias) or a ``variant`` of :func:`trial`'s keywords.  Returns ``{"name",
    "title", "variant", "summary", "trajectory", "controller", "x0"}``."""
    if name not in STUDIES:
        raise ValueError(f"study = {name!r} is not one of {sorted(STUDIES)}")
    spec = STUDIES[name]
    tr, ctrl, x0 = trial(spec["disturbance"], **variant)
    return {
        "name": name,
        "title": spec["title"],
        "variant": dict(variant),
        "summary": metrics(tr, ctrl, x0),
        "trajectory": tr,
        "controller": ctrl,
        "x0": x0,
    }


def paper_fig13_14(**variant) -> dict:
    return run("paper-fig13-14", **variant)


def paper_fig15(**variant) -> dict:
    return run("paper-fig15", **variant)


VARIANTS = {
    "paper": {},
    "push_robot_only": {"reaches_model": False},
    "model_torso_rod_leg": {"model_inertia": "torso"},
    "model_rods": {"model_inertia": "rod"},
    "robot_inertia_about_joint": {"robot_inertia": "table_about_joint"},
    "robot_rods": {"robot_inertia": "rod"},
    "shifted_model_foot": {"shift_model_foot": True},
}


def table(names=tuple(STUDIES), variants=VARIANTS) -> pd.DataFrame:
    """One tidy row per (study, variant): every number of :func:`metrics`."""
    rows = []
    for name in names:
        for label, kw in variants.items():
            res = run(name, **kw)
            rows.append({"study": name, "variant": label, **res["summary"]})
    return pd.DataFrame(rows)


def main(argv=None) -> int:
    """``python -m studies.model_tracking [--variants] [--out DIR]``: print the two
    studies' numbers (with ``--variants``, every reading of :data:`VARIANTS`), and
    write the table to ``DIR``.  The plots and the stored trajectories of the paper's
    reading: ``balance-lab run paper-fig13-14 paper-fig15``."""
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="python -m studies.model_tracking", description=main.__doc__)
    ap.add_argument("--variants", action="store_true", help="run every variant too")
    ap.add_argument("--out", default=None, help="folder for table.csv")
    args = ap.parse_args(argv)
    variants = VARIANTS if args.variants else {"paper": {}}
    df = table(variants=variants)
    with pd.option_context("display.width", 200, "display.max_columns", 100):
        print(df.set_index(["study", "variant"]).T.to_string())
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        df.to_csv(out / "table.csv", index=False)
        print(f"wrote {out}/table.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
