"""Study ``humanoid-fig6``: Fig. 6 on a robot, the largest push TALOS survives under each
template controller driven through the whole-body QP, beside the same controller's
number on the fitted template.

For each template controller of :data:`CONTROLLERS` and each direction (forward, then
backward), :func:`robot_max_impulse` bisects the impulse of a force pulse at the torso's
centre of mass (``PULSE_S`` long, at ``PUSH_T_S`` of a ``T_FINAL_S`` trial) that the
robot survives by the physics verdict of :mod:`lab.sim.engines.mujoco_robot`, with
``controllers.wholebody.WholeBody`` (imported when a robot number is asked for, so the
template side runs without it: its columns are then NaN and ``note`` says why).
Beside it: :func:`template_max_impulse`, the very same template controller (the one
inside the whole-body controller) on the fitted double pendulum
(:func:`lab.core.humanoid.fit_template`) in the lab's engine under the lab's failure
rule with the soles' foot; ``m w d`` (:func:`lab.core.humanoid.lipm_ankle_bound`); the
template's recoverability bound (:func:`lab.recoverability_bound`, the hip limited to
the robot's two hip pitch motors; backward: forward on the mirrored foot); the
whole-body controller's ``solve_us_p99`` and ``realtime``
(:func:`lab.sim.metrics.realtime_stats`, budget one period) at the largest survived push.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

import controllers
from lab.core.contact import Contact
from lab.core.disturbances import Impulse
from lab.core.failure import FailureCriteria
from lab.core.humanoid import fit_template, lipm_ankle_bound, talos
from lab.core.models import build_model
from lab.sim.engines import mujoco_robot
from lab.sim.imperfections import Actuation, Sensing
from lab.sim.metrics import realtime_stats
from lab.sim.simulate import simulate
from lab.sim.trial import Trial

CONTROLLERS = ("lqr", "lqr_sat", "clqr", "copr", "copr_hip", "nmpc_rt")
DIRECTIONS = (1, -1)  # forward (a push from behind), backward
T_FINAL_S = 3.0  # [s] the robot's trial
DT_S = 5e-4  # [s] the robot's MuJoCo step
PUSH_T_S = 0.2  # [s] the push starts here (the whole-body controller settles first)
PULSE_S = 0.01  # [s] the force pulse's length (10 ms: a short shove)
RESOLUTION_NS = 0.5  # [N s] bisection resolution on the robot (each probe is a 3 s trial)
TEMPLATE_RESOLUTION_NS = 0.1  # [N s] on the template, as paper-fig6
HIGH_FRACTION = 1.3  # the bracket's top: this times the ankle bound m w d
MODEL = "double_pendulum"  # the reports draw the template's stick figure
COLUMNS = (
    "controller",
    "direction",
    "max_impulse_Ns",
    "template_max_impulse_Ns",
    "lipm_ankle_bound_Ns",
    "template_bound_Ns",
    "kept_fraction",
    "solve_us_p99",
    "realtime",
    "first_failure",
    "first_failure_Ns",
    "stand_drift_mm",
    "note",
)
STUDIES = {
    "humanoid-fig6": dict(
        title="TALOS under pushes: template controllers through the whole-body QP (Fig. 6)",
        plots=["robot_bars"],
    )
}
# one case of the lab's engine per (controller, direction): the rows run in parallel on
# the study runner's workers and resume one by one (lab.engine.python_study)
CASES = {
    "humanoid-fig6": [{"controller": c, "direction": d} for c in CONTROLLERS for d in DIRECTIONS]
}


def __getattr__(name: str):
    if name == "FOOT_M":  # the template's foot, computed from the robot when asked for
        return talos().template_foot_m
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def template_controller(name: str, model, foot_m, hip_limit_Nm: float):
    """Registry controller ``name`` on the fitted template, given the robot's foot and
    hip limit where it takes them (``foot_m``, ``torque_limit_Nm``)."""
    accepts = controllers.registry.parameters(name)
    params = {}
    if "foot_m" in accepts:
        params["foot_m"] = tuple(foot_m)
    if "torque_limit_Nm" in accepts:
        params["torque_limit_Nm"] = float(hip_limit_Nm)
    return controllers.make(name, model, **params)


def bisect(survives, high: float, resolution: float) -> tuple[float, float, str | None]:
    """(largest survived, smallest failed, the failure there) on ``[0, high]``,
    assuming survival is monotone in the impulse; ``survives(p) -> failure or None``."""
    first = survives(0.0)
    if first is not None:
        return math.nan, 0.0, first
    top = survives(high)
    if top is None:
        return high, math.nan, None
    lo, hi, why = 0.0, high, top
    while hi - lo > resolution:
        mid = 0.5 * (lo + hi)
        f = survives(mid)
        if f is None:
            lo = mid
        else:
            hi, why = mid, f
    return lo, hi, why


def robot_trial(robot, ctrl, impulse_Ns: float, stop: bool = True) -> Trial:
    """The robot's trial: ``impulse_Ns`` (signed: + forward) at the torso at ``PUSH_T_S``."""
    n = int(round(T_FINAL_S / DT_S))
    dists = (Impulse(impulse_Ns, t=PUSH_T_S),) if impulse_Ns else ()
    return Trial(
        model=robot, controller=ctrl, disturbances=dists, t_final=T_FINAL_S, dt=DT_S,
        n_steps=n, x0=robot.rest_state, criteria=FailureCriteria(), record_dt=1e-3,
        sensing=Sensing(), actuation=Actuation(), latency="ideal", stop_on_failure=stop,
        engine="mujoco", contact=Contact(pulse_s=PULSE_S),
    )


def robot_max_impulse(
    robot, ctrl, direction: int, high: float, resolution: float = RESOLUTION_NS
) -> dict:
    """The bisection on the robot with ``ctrl`` to ``resolution`` [N s]; the summary and
    the best trajectory."""
    best = {}

    def survives(p):
        tr = mujoco_robot.run(robot_trial(robot, ctrl, direction * p))
        if p == 0.0:  # standing: how far the CM wanders over the trial
            best["stand_drift_mm"] = 1e3 * float(np.nanmax(np.abs(tr.com[:, 0] - tr.com[0, 0])))
        if tr.failure is None:
            best["trajectory"], best["impulse_Ns"] = tr, p
        return tr.failure

    lo, hi, why = bisect(survives, high, resolution)
    out = {"max_impulse_Ns": lo, "first_failure_Ns": hi, "first_failure": why or ""}
    out["stand_drift_mm"] = best.get("stand_drift_mm", math.nan)
    tr = best.get("trajectory")
    out.update(solve_us_p99=math.nan, realtime="")
    if tr is not None:
        rt = realtime_stats(
            tr.info, tr.t, {**tr.meta, "budget_s": ctrl.period_s}, ctrl.period_s
        )
        out.update(solve_us_p99=rt["solve_us_p99"], realtime=rt["realtime"])
    return {**out, "trajectory": tr}


def save_trajectory(path, traj, **labels) -> None:
    """The arrays :mod:`lab.reports.robot_anim` draws (``t``, ``q``, ``push_x_N``) and
    ``labels`` as an ``.npz`` file."""
    np.savez_compressed(path, t=traj.t, q=traj.q, push_x_N=traj.info["push_x_N"], **labels)


def template_max_impulse(ctrl, model, foot_m, direction: int, high: float) -> float:
    """The template controller ``ctrl`` on the fitted template ``model`` in the lab's
    engine (Fig. 6's trial: an impulse at t = 0, on the upper link at the height of the
    robot's torso CM, ``meta["push_at"]``; the lab's failure rule on the soles' foot)."""
    crit = FailureCriteria(foot_m=tuple(foot_m))
    at = model.params.meta["push_at"]

    def survives(p):
        imp = Impulse(direction * p, at=at)
        return simulate(model, ctrl, imp, criteria=crit, stop_on_failure=True).failure

    return bisect(survives, high, TEMPLATE_RESOLUTION_NS)[0]


def template_bound(robot, direction: int) -> tuple[float, str]:
    """The fitted template's recoverability bound (NaN and why, if it cannot run); a
    backward push is a forward one on the mirrored foot (the template is symmetric)."""
    from lab.analysis.bound import recoverability_bound

    params = fit_template(robot)
    heel, toe = params.meta["foot_m"]
    foot = (heel, toe) if direction > 0 else (-toe, -heel)
    try:
        res = recoverability_bound(
            build_model(params), disturbance_point=(-1, params.meta["push_at"]), foot=foot,
            torque_limit_Nm=params.meta["hip_torque_limit_Nm"],
        )
    except Exception as err:  # noqa: BLE001 - a bound that cannot run is a note, not a stop
        return math.nan, f"bound: {type(err).__name__}: {err}"
    return (float(res.impulse_Ns), "") if res.success else (math.nan, f"bound: {res.status}")


def whole_body(robot, name: str):
    """(``controllers.wholebody.WholeBody`` on ``name``, "") or (None, why) where the
    whole-body controller is not there yet."""
    try:
        from controllers.wholebody import WholeBody
    except ImportError as err:
        return None, f"no whole-body controller ({err})"
    return WholeBody(robot, template=name), ""


def row(name: str, direction: int, robot_side: bool = True) -> dict:
    """The row of controller ``name`` pushed in ``direction`` (1 forward, -1 backward),
    with the robot's largest survived push under ``"trajectory"`` (None if none)."""
    robot = talos()
    lipm = lipm_ankle_bound(robot, direction)
    high = HIGH_FRACTION * lipm
    wb, why = whole_body(robot, name) if robot_side else (None, "robot side not asked")
    res = dict(max_impulse_Ns=math.nan, first_failure_Ns=math.nan, first_failure="",
               solve_us_p99=math.nan, realtime="", stand_drift_mm=math.nan,
               trajectory=None)  # fmt: skip
    if wb is not None:
        res = robot_max_impulse(robot, wb, direction, high)
        tmpl_ctrl, tmpl_model = wb.template, wb.template_model  # the very same controller
    else:
        params = fit_template(robot)
        tmpl_model = build_model(params)
        tmpl_ctrl = template_controller(
            name, tmpl_model, params.meta["foot_m"], params.meta["hip_torque_limit_Nm"]
        )
    tmpl = template_max_impulse(tmpl_ctrl, tmpl_model, robot.template_foot_m, direction, high)
    out = {"controller": name, "direction": "forward" if direction > 0 else "backward"}
    out.update(
        max_impulse_Ns=res["max_impulse_Ns"],
        template_max_impulse_Ns=tmpl,
        lipm_ankle_bound_Ns=lipm,
        kept_fraction=res["max_impulse_Ns"] / tmpl if tmpl else math.nan,
        solve_us_p99=res["solve_us_p99"],
        realtime=res["realtime"],
        first_failure=res["first_failure"],
        first_failure_Ns=res["first_failure_Ns"],
        stand_drift_mm=res["stand_drift_mm"],
        note=why,
        trajectory=res["trajectory"],
    )
    return out


def _job(args):
    kind, *rest = args
    return template_bound(talos(), *rest) if kind == "bound" else row(*rest)


def rows(names=CONTROLLERS, directions=DIRECTIONS, robot_side: bool = True, workers: int = 2):
    """Every row of :func:`row` (in :data:`COLUMNS` order, plus ``"trajectory"``), the
    template's bound beside each; ``workers`` processes share the searches."""
    jobs = [("bound", d) for d in directions]
    jobs += [("row", n, d, robot_side) for n in names for d in directions]
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            done = pool.map(_job, jobs, chunksize=1)
    else:
        done = [_job(j) for j in jobs]
    bounds = dict(zip(directions, done[: len(directions)], strict=True))
    out = []
    for r in done[len(directions) :]:
        b, note = bounds[1 if r["direction"] == "forward" else -1]
        r["template_bound_Ns"] = b
        r["note"] = "; ".join(n for n in (r["note"], note) if n)
        out.append({k: r[k] for k in (*COLUMNS, "trajectory")})
    return out


def run(name: str = "humanoid-fig6", **variant) -> dict:
    """Run the study (``variant``: :func:`rows`'s keywords, or one case of
    :data:`CASES`, ``controller`` and ``direction``: its row).  ``summary`` is the best
    forward row (a case's own row); ``rows`` every row; ``trajectory`` the robot's
    largest survived push."""
    if name not in STUDIES:
        raise ValueError(f"study = {name!r} is not one of {sorted(STUDIES)}")
    if "controller" in variant:
        name_, dir_ = variant.pop("controller"), int(variant.pop("direction", 1))
        variant = {"names": (name_,), "directions": (dir_,), "workers": 1, **variant}
    all_rows = rows(**variant)
    fwd = [r for r in all_rows if r["direction"] == "forward"] if len(all_rows) > 1 else all_rows
    best = max(fwd, key=lambda r: np.nan_to_num(r["max_impulse_Ns"], nan=-1.0), default=None)
    table = pd.DataFrame([{k: r[k] for k in COLUMNS} for r in all_rows], columns=list(COLUMNS))
    return {
        "name": name,
        "title": STUDIES[name]["title"],
        "variant": dict(variant),
        "summary": {k: best[k] for k in COLUMNS} if best else {},
        "rows": table,
        "trajectory": best["trajectory"] if best else None,
    }


def main(argv=None) -> int:
    """``python -m studies.humanoid_fig6 [--controllers a,b] [--template-only] [--out DIR]``:
    print the table and write ``DIR/table.csv``."""
    import argparse
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="python -m studies.humanoid_fig6", description=main.__doc__)
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--template-only", action="store_true", help="skip the robot searches")
    ap.add_argument("--out", default=None, help="folder for table.csv")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    args = ap.parse_args(argv)
    names = tuple(n for n in args.controllers.split(",") if n)
    unknown = sorted(set(names) - set(controllers.available()))
    if unknown:
        raise SystemExit(f"--controllers {unknown} not registered: {controllers.available()}")
    res = run(names=names, robot_side=not args.template_only, workers=args.workers)
    with pd.option_context("display.width", 200, "display.max_columns", 100):
        print(res["rows"].to_string(index=False))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        res["rows"].to_csv(out / "table.csv", index=False)
        print(f"wrote {out}/table.csv")
        if res["trajectory"] is not None:  # the GIF: python -m lab.reports.robot_anim
            best = res["summary"]
            save_trajectory(out / "largest_push.npz", res["trajectory"],
                            controller=best["controller"], impulse_Ns=best["max_impulse_Ns"])
            print(f"wrote {out}/largest_push.npz")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
