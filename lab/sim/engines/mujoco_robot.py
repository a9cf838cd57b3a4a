"""The floating-base robot's trial in MuJoCo: ``run(trial) -> Trajectory``.

For a :class:`lab.core.humanoid.Humanoid` (``engines = ("mujoco",)``).  MuJoCo steps the
robot at ``trial.dt`` (the ``implicitfast`` integrator; the model's own step is 0.5 ms);
a sampled controller is called every ``period_s`` with ``x = [qpos; qvel]`` and its
torques ``u`` (one per actuated joint, clipped to the effort limits) are held between
samples, applied at once (latency ``"ideal"``, the only timing model here).  The
soles' friction and contact softness are ``trial.contact``'s; an
:class:`~lab.core.disturbances.Impulse` is a force pulse of ``impulse / pulse_s`` over
``trial.contact.pulse_s`` at the torso's centre of mass, a
:class:`~lab.core.disturbances.Push` its own force there, both along +x (forward).

The lab's :class:`~lab.core.failure.FailureCriteria` (a CoP rule on a pinned foot) do
not apply: ``Trajectory.failure`` is the physics verdict of :func:`verdict`, on every
record.  ``meta["physics"]`` holds it with the measures it rests on; ``meta`` also
carries ``first_roll_s``, ``max_foot_pitch_rad`` and ``max_slip_m``.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from lab.core.disturbances import Impulse, Push
from lab.sim.trajectory import Trajectory

FALL_CM_DROP_M = 0.2  # [m] the CM this far below its rest height: falling
FALL_TILT_RAD = 1.0  # [rad] the pelvis tilted this far from upright: falling
REST_SPEED_MPS = 0.05  # [m/s] the CM still moving faster at t_final: falling (not at rest)
LIFT_TOL_M = 1e-3  # [m] a sole corner this far above the floor has lifted (the sole rolls)
SOLVER_KEYS = ("status", "qp_status")  # a nonzero value of these in Command.info: "solver"
PHYSICS_FAILURES = ("simulator", "solver", "falling", "tipping", "sliding")


def _check_trial(trial) -> None:
    """Refuse what this engine does not model, naming it."""
    if getattr(trial.controller, "kind", None) != "sampled":
        raise ValueError(
            f"controller = {trial.controller!r} is not allowed on model 'talos': the robot "
            "takes a sampled controller (controllers.base.SampledController)"
        )
    if trial.controller.model is not trial.model and getattr(
        trial.controller.model, "nq", None
    ) != trial.model.nq:
        raise ValueError(
            f"controller was built for a model with nq = {trial.controller.model.nq}, but the "
            f"robot has nq = {trial.model.nq}"
        )
    if trial.latency != "ideal":
        raise ValueError(
            f"latency = {trial.latency!r} is not allowed on model 'talos': only 'ideal'"
        )
    if not (trial.sensing.ideal and trial.actuation.ideal):
        raise ValueError(
            "sensing and actuation imperfections are not allowed on model 'talos': leave "
            "them ideal"
        )
    period = trial.controller.period_s
    n_sub = int(round(period / trial.dt))
    if n_sub < 1 or not math.isclose(n_sub * trial.dt, period, rel_tol=1e-9):
        raise ValueError(
            f"period_s = {period!r} is not allowed with dt = {trial.dt!r}: the control period "
            "must be a whole number of simulation steps"
        )
    trial.contact.check_step(trial.dt)


def _forces(trial, robot) -> np.ndarray:
    """(n_steps,) the horizontal force [N] on the torso at each step."""
    fx = np.zeros(trial.n_steps)
    for dist in trial.disturbances:
        robot.check_link(dist.link)
        if isinstance(dist, Impulse):
            pulse = trial.contact.pulse_s
            dist = Push(dist.magnitude_Ns / pulse, pulse, link=dist.link, t=dist.t)
        if not isinstance(dist, Push):
            raise ValueError(f"disturbance = {dist!r} is not allowed: use lab.Impulse or lab.Push")
        fx += dist.per_step(trial.n_steps, trial.dt)[0]
    return fx


def _record_stride(n_steps: int, n_sub: int, dt: float, record_dt: float) -> int:
    """Steps per record: the largest divisor of the trial and of the control period not
    above ``record_dt / dt``."""
    base = math.gcd(n_steps, n_sub)
    want = min(base, max(1, int(round(record_dt / dt))))
    return max(s for s in range(1, want + 1) if base % s == 0)


def _start(trial, robot) -> np.ndarray:
    """``trial.x0``, or the robot's rest state for the lab's default (all zeros)."""
    x0 = np.asarray(trial.x0, dtype=float)
    if x0.shape != (robot.nx,):
        raise ValueError(f"x0 has shape {x0.shape}: it must be {robot.nx} numbers")
    return robot.rest_state.copy() if not x0.any() else x0.copy()


def run(trial) -> Trajectory:
    """Simulate ``trial`` on the robot (see the module docstring)."""
    import mujoco

    robot = trial.model
    _check_trial(trial)
    m = copy.deepcopy(robot.mj)  # the trial's contact and step; the shared model untouched
    m.opt.timestep = trial.dt
    soles = robot.sole_geoms()
    for g in soles:
        m.geom_friction[g, 0] = trial.contact.friction
        m.geom_solref[g] = (trial.contact.timeconst_s, trial.contact.dampratio)
    d = mujoco.MjData(m)
    x0 = _start(trial, robot)
    d.qpos[:], d.qvel[:] = x0[: m.nq], x0[m.nq :]
    mujoco.mj_forward(m, d)
    fx = _forces(trial, robot)
    torso = robot.check_link(-1)
    ctrl = trial.controller
    n_sub = int(round(ctrl.period_s / trial.dt))
    k = _record_stride(trial.n_steps, n_sub, trial.dt, trial.record_dt)
    n_rec = trial.n_steps // k
    rec = _Recorder(m, robot, soles, n_rec + 1)
    rec.take(0, d, np.zeros(m.nu))
    lim = robot.effort_Nm
    ctrl.reset(x0)
    infos: list[dict] = []
    u = np.zeros(m.nu)
    last = 0  # the last simulated record
    for step in range(trial.n_steps):
        if step % n_sub == 0:
            x = np.concatenate([d.qpos, d.qvel])
            cmd = ctrl.control(step * trial.dt, x)
            info = dict(cmd.info)
            infos.append(info)
            u = np.asarray(cmd.u, dtype=float).ravel()
            bad = u.shape != (m.nu,) or not np.isfinite(u).all()
            if bad or any(info.get(key, 0) for key in SOLVER_KEYS):
                why = f"command of shape {u.shape}, not {m.nu} finite torques" if bad else ""
                rec.fail("solver", why or f"controller status {info}", step * trial.dt)
                break  # no command to apply: the trial ends here
            u = np.clip(u, -lim, lim)
            d.ctrl[:] = u
        d.xfrc_applied[torso, 0] = fx[step]
        mujoco.mj_step(m, d)
        if (step + 1) % k == 0:
            last = (step + 1) // k
            rec.take(last, d, u)
            rec.push[last] = fx[step]
            failure, detail = rec.verdict(last, trial.contact)
            if failure:
                rec.fail(failure, detail, last * k * trial.dt)
                if trial.stop_on_failure or failure == "simulator":
                    break
    if rec.first is None:
        failure, detail = rec.at_rest(last)
        if failure:
            rec.fail(failure, detail, last * k * trial.dt)
    return rec.trajectory(trial, k, last, infos, n_sub)


class _Recorder:
    """The per-record arrays of a robot trial and the physics verdict on them."""

    def __init__(self, m, robot, soles, n: int):
        self.m, self.robot, self.soles = m, robot, np.array(soles)
        self.q = np.full((n, m.nq), np.nan)
        self.v = np.full((n, m.nv), np.nan)
        self.tau = np.full((n, m.nu), np.nan)
        self.com = np.full((n, 3), np.nan)
        self.cop = np.full((n, 2, 2), np.nan)  # per sole (x, y) [m], world frame
        self.fz = np.full((n, 2), np.nan)  # per sole normal force [N]
        self.fx = np.full((n, 2), np.nan)  # per sole horizontal (x) force on the robot [N]
        self.corner_z = np.full((n, 2, 4), np.nan)  # bottom corners' heights [m]
        self.tilt = np.full((n, 2), np.nan)  # each sole's angle from flat [rad]
        self.sole_xy = np.full((n, 2, 2), np.nan)  # each sole's centre (x, y) [m]
        self.pelvis_tilt = np.full(n, np.nan)
        self.push = np.zeros(n)  # the force on the torso over the step ending here [N]
        self.first = None  # the first (failure, detail, time) seen, when the trial goes on
        self.bad_qacc = 0
        sizes = [m.geom_size[g] for g in soles]
        self.local = np.array(
            [[[sx, sy, -sz], [sx, -sy, -sz], [-sx, sy, -sz], [-sx, -sy, -sz]]
             for sx, sy, sz in sizes]
        )  # (sole, corner, xyz) in the sole's frame
        self._f = np.zeros((16, 6))  # contact forces (two box soles on a plane: 8)

    def take(self, r: int, d, u) -> None:
        import mujoco

        m, soles = self.m, self.soles
        self.q[r], self.v[r], self.tau[r] = d.qpos, d.qvel, u
        self.com[r] = d.subtree_com[0]
        R = d.geom_xmat[soles].reshape(2, 3, 3)
        pos = d.geom_xpos[soles]
        self.corner_z[r] = pos[:, None, 2] + np.einsum("scj,sj->sc", self.local, R[:, 2, :])
        self.tilt[r] = np.arccos(np.clip(R[:, 2, 2], -1.0, 1.0))
        self.sole_xy[r] = pos[:, :2]
        zb = d.xmat[1, 8]  # the base's z axis against the vertical
        self.pelvis_tilt[r] = math.acos(max(-1.0, min(1.0, zb)))
        n = d.ncon
        fz, fx, mom = np.zeros(2), np.zeros(2), np.zeros((2, 2))
        if n:
            con = d.contact
            geom = con.geom[:n]
            if n > len(self._f):
                self._f = np.zeros((n, 6))
            F = self._f[:n]
            for c in range(n):
                mujoco.mj_contactForce(m, d, c, F[c])
            # rows of frame: normal, tangent 1, tangent 2
            f = np.einsum("ci,cij->cj", F[:, :3], con.frame[:n].reshape(n, 3, 3))
            s0, s1 = self.soles
            g0, g1 = geom[:, 0], geom[:, 1]
            # the force acts on geom[1]; on a sole that is geom[0], it is minus that
            sign = np.where((g0 == s0) | (g0 == s1), -1.0, 1.0)
            side = ((g0 == s1) | (g1 == s1)).astype(int)
            hit = (g0 == s0) | (g0 == s1) | (g1 == s0) | (g1 == s1)
            f = f * (sign * hit)[:, None]
            np.add.at(fz, side, f[:, 2])
            np.add.at(fx, side, f[:, 0])
            np.add.at(mom, side, f[:, 2:3] * con.pos[:n, :2])
        self.fz[r], self.fx[r] = fz, fx
        with np.errstate(invalid="ignore", divide="ignore"):
            self.cop[r] = np.where(fz[:, None] > 1e-9, mom / fz[:, None], np.nan)
        self.bad_qacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number

    def verdict(self, r: int, contact) -> tuple[str | None, str]:
        """The physics verdict at record ``r``: (failure or None, detail)."""
        if not (np.isfinite(self.q[r]).all() and np.isfinite(self.v[r]).all()) or self.bad_qacc:
            return "simulator", "the state is not finite or MuJoCo reported a bad acceleration"
        drop = self.com[0, 2] - self.com[r, 2]
        if drop > FALL_CM_DROP_M or self.pelvis_tilt[r] > FALL_TILT_RAD:
            tilt = self.pelvis_tilt[r]
            return "falling", f"CM {drop:.3f} m below rest, pelvis tilt {tilt:.2f} rad"
        if self.tilt[r].max() > contact.max_foot_pitch_rad:
            return "tipping", f"a sole tilted {self.tilt[r].max():.3f} rad"
        slip = np.linalg.norm(self.sole_xy[r] - self.sole_xy[0], axis=1).max()
        if slip > contact.max_slip_m:
            return "sliding", f"a sole slid {slip:.3f} m"
        return None, ""

    def fail(self, failure: str, detail: str, t: float) -> None:
        """Keep the first failure (a trial may run on after it)."""
        if self.first is None:
            self.first = (failure, detail, t)

    def at_rest(self, r: int) -> tuple[str | None, str]:
        """``falling`` if the base still moves at the last record, else no failure."""
        if r < 1:
            return None, ""
        speed = np.linalg.norm(self.v[r, :2])  # the base's horizontal speed [m/s]
        if speed > REST_SPEED_MPS:
            return "falling", f"the base still moves at {speed:.3f} m/s at t_final"
        return None, ""

    def measures(self, last: int, dt_rec: float) -> dict:
        lifted = (self.corner_z[: last + 1] - self.corner_z[0]) > LIFT_TOL_M
        rolled = np.flatnonzero(lifted.any(axis=(1, 2)))
        slip = np.linalg.norm(self.sole_xy[: last + 1] - self.sole_xy[0], axis=2)
        return {
            "first_roll_s": float(rolled[0] * dt_rec) if rolled.size else None,
            "max_foot_pitch_rad": float(np.nanmax(self.tilt[: last + 1])),
            "max_slip_m": float(np.nanmax(slip)),
            "max_cm_drop_m": float(np.nanmax(self.com[0, 2] - self.com[: last + 1, 2])),
        }

    def trajectory(self, trial, k, last, infos, n_sub) -> Trajectory:
        failure, detail, t_fail = self.first or (None, "", None)
        dt_rec = k * trial.dt
        n = self.q.shape[0]
        t = np.arange(n) * dt_rec
        fz = self.fz.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cop_x = np.nansum(self.cop[:, :, 0] * self.fz, axis=1) / fz
        keys = sorted({key for i in infos for key in i})
        idx = np.minimum(np.arange(n) * k // n_sub, max(len(infos) - 1, 0))
        info = {
            key: np.array([i.get(key, np.nan) for i in infos], dtype=float)[idx] for key in keys
        }
        for s, side in enumerate(("left", "right")):
            info[f"cop_{side}_x_m"] = self.cop[:, s, 0]
            info[f"cop_{side}_y_m"] = self.cop[:, s, 1]
            info[f"fz_{side}_N"] = self.fz[:, s]
            info[f"tilt_{side}_rad"] = self.tilt[:, s]
            for c in range(4):
                info[f"corner_{side}{c}_z_m"] = self.corner_z[:, s, c]
        info["com_y_m"] = self.com[:, 1]
        info["push_x_N"] = self.push
        measures = self.measures(last, dt_rec)
        physics = {
            "failure": failure,
            "failure_time": t_fail,
            "detail": detail,
            **measures,
        }
        return Trajectory(
            t=t,
            q=self.q,
            v=self.v,
            tau=self.tau,
            cop=cop_x,
            f_normal=fz,
            f_tangent=self.fx.sum(axis=1),
            com=self.com[:, [0, 2]],
            info=info,
            failure=failure,
            failure_time=t_fail,
            failure_detail=detail,
            meta={
                "engine": "mujoco",
                "model": trial.model.name,
                "dt": trial.dt,
                "t_final": trial.t_final,
                "record_dt": dt_rec,
                "latency": "ideal",
                "latency_s": 0.0,
                "control_period_s": trial.controller.period_s,
                "contact": trial.contact.as_dict(),
                "physics": physics,
                **measures,
            },
        )
