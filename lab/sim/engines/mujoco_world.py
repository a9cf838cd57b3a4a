"""One MuJoCo trial's model, data and per-step record (used by :mod:`lab.sim.engines.mujoco`).

:class:`World` compiles the chain on its foot (:func:`lab.core.mjcf.build_spec`) at the
trial's step, settles the foot on the ground, and steps it, writing every step's state
and the foot's ground reaction into preallocated arrays, so the failure rule and the
physics verdict see every step.  MuJoCo's ``mj_step`` evaluates the forces at the
state it starts from, so after step ``j`` the data's contacts and constraint forces
belong to the state of step ``j``: the record of that state is taken there.

The ground reaction per step is the constraint force on the foot's planar joints,
``(F_x, F_z, M_y)`` at the ankle; its CoP on the floor, relative to the ankle, is
``x_cop = ((z_floor - z_ankle) F_x - M_y) / F_z``.  At each record the same CoP is
computed a second way, from the contacts themselves (``mj_contactForce``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from lab.core.mjcf import build_spec, link_body

_BAD = (
    int(mujoco.mjtWarning.mjWARN_BADQACC),
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
)
SETTLE_TIMECONSTS = 50  # the foot settles onto the ground for this many time constants


class World:
    """The compiled model and its per-step arrays over ``n_steps`` steps of ``dt``.

    * ``Q``: (n_steps + 1, nq) MuJoCo's positions at every step (the foot's joints
      first when it is free); ``V`` (nv) and ``T`` (nu, the applied joint torques) at
      every record step and the last (at every step when the foot is welded: the
      lab's Eqs. (4)-(5) need them); NaN where not simulated.
    * ``F``: (n_steps + 1, 3) the foot's ``(F_x, F_z, M_y)`` at the ankle, per step.
    * ``rec``: per recorded sample, the contact-force CoP, normal and tangential
      force, the chain's CoM and whether a link touches the ground.
    * ``bad_step``: the first step MuJoCo warned of (bad acceleration, position or
      velocity, or a NaN), else None; stepping stops there.
    """

    def __init__(self, params, contact, foot_m, dt, n_steps, k, welded, forces):
        self.spec = build_spec(params, contact, foot_m, welded=welded, dt=dt)
        self.m = self.spec.compile()
        self.d = mujoco.MjData(self.m)
        self.welded = welded
        self.off = 0 if welded else 3
        self.n = params.n
        self.dt, self.n_steps, self.k = dt, n_steps, k
        self.h = contact.ankle_height_m
        self.timeconst = contact.timeconst_s
        self.Q = np.full((n_steps + 1, self.m.nq), np.nan)
        self.V = np.full((n_steps + 1, self.m.nv), np.nan)
        self.T = np.full((n_steps + 1, self.n), np.nan)
        self.F = np.full((n_steps + 1, 3), np.nan)
        n_rec = n_steps // k + 1
        self.rec = {
            "cop": np.full(n_rec, np.nan),
            "f_normal": np.full(n_rec, np.nan),
            "f_tangent": np.full(n_rec, np.nan),
            "com": np.full((n_rec, 2), np.nan),
            "link_touch": np.zeros(n_rec, dtype=bool),
        }
        self.rec_cop, self.rec_fn, self.rec_ft = (
            self.rec[key] for key in ("cop", "f_normal", "f_tangent")
        )
        self.rec_com, self.rec_touch = self.rec["com"], self.rec["link_touch"]
        self.sole = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_GEOM, "sole")
        link_geoms = [
            mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_GEOM, f"{link_body(i)}_geom")
            for i in range(self.n)
        ]
        assert min(link_geoms) > self.sole  # build_spec adds the links after the sole
        self.base = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, link_body(0))
        # forces: (link, arm [m] from the link's CoM along it, fx per step [N])
        self.forces = [
            (mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, link_body(i)), i, arm, fx)
            for i, arm, fx in forces
        ]
        pushed = np.zeros(n_steps, dtype=bool)
        for *_, fx in self.forces:
            pushed |= fx != 0
        self.pushed = pushed.tolist()  # a Python list: indexed once per step
        self.bad_step: int | None = None
        self._f6 = np.zeros(6)

    # --- start -----------------------------------------------------------------
    def reset(self, x0: np.ndarray) -> None:
        """Stand the chain at ``x0``: the foot first settles onto the ground with the
        chain held at ``x0``'s angles, then every velocity is set."""
        m, d, off, n = self.m, self.d, self.off, self.n
        mujoco.mj_resetData(m, d)
        d.qpos[off:] = x0[:n]
        if not self.welded:
            n_settle = max(1, math.ceil(SETTLE_TIMECONSTS * self.timeconst / self.dt))
            for _ in range(n_settle):
                mujoco.mj_step(m, d)
                d.qpos[0], d.qpos[2], d.qpos[off:] = 0.0, 0.0, x0[:n]
                d.qvel[0], d.qvel[2], d.qvel[off:] = 0.0, 0.0, 0.0
            d.qvel[1] = 0.0
        d.qvel[off:] = x0[n : 2 * n]
        d.time = 0.0
        for w in _BAD:
            d.warning[w].number = 0
            d.warning[w].lastinfo = 0
        self.Q[0], self.V[0] = d.qpos, d.qvel

    # --- per step ----------------------------------------------------------------
    def apply_forces(self, j: int) -> None:
        """The disturbance forces of step ``j`` on ``xfrc_applied``: the force at its
        point is the same force at the link's CoM plus the moment ``arm cos(phi) f_x``
        about y (``phi`` the link's absolute angle)."""
        d = self.d
        d.xfrc_applied[:] = 0.0
        q = d.qpos
        pitch = 0.0 if self.welded else q[2]
        for body, i, arm, fx in self.forces:
            f = fx[j]
            if f:
                phi = pitch + q[self.off : self.off + i + 1].sum()
                d.xfrc_applied[body, 0] += f
                d.xfrc_applied[body, 4] += arm * math.cos(phi) * f

    def clear_forces(self) -> None:
        self.d.xfrc_applied[:] = 0.0

    def after_step(self, j: int) -> bool:
        """After step ``j`` (a record step or the last): has MuJoCo reset the data?  Its
        checks of a bad acceleration, position or velocity (a NaN among them) warn and
        reset the data, time included, so a clock behind the steps taken is the sign.
        Else record a record step.  True: stop."""
        d = self.d
        if d.time < (j + 0.5) * self.dt or d.qpos[0] != d.qpos[0]:  # a NaN differs
            self.bad_step = j
            return True
        if j % self.k == 0:
            self.record(j // self.k, j)
        return False

    def warned(self) -> str:
        """MuJoCo's warnings of this trial, by name and count."""
        names = {int(mujoco.mjtWarning.mjWARN_BADQACC): "bad qacc", _BAD[1]: "bad qpos",
                 _BAD[2]: "bad qvel"}
        return ", ".join(f"{names[w]} x{self.d.warning[w].number}" for w in _BAD
                         if self.d.warning[w].number) or "a NaN"

    def finish(self, j_end: int) -> None:
        """The state and forces of the last step (one ``mj_forward``) and its record."""
        d = self.d
        mujoco.mj_forward(self.m, d)
        self.V[j_end] = d.qvel
        if np.isnan(self.T[j_end]).any():  # a held torque: the one acting at the end
            self.T[j_end] = d.qfrc_applied[self.off :]
        if not self.welded:
            self.F[j_end] = d.qfrc_constraint[:3]
        if j_end % self.k == 0:
            self.record(j_end // self.k, j_end)

    def record(self, r: int, j: int) -> None:
        """Record ``r`` of the state of step ``j`` (the data's forward quantities).  Small
        Python lists, not numpy: a record is a handful of contacts."""
        m, d = self.m, self.d
        sc = d.subtree_com[self.base]
        self.rec_com[r, 0], self.rec_com[r, 1] = sc[0], sc[2]
        if self.welded:
            return
        con = d.contact
        geoms = con.geom.tolist()  # one row per active contact
        if not geoms:
            self.rec_cop[r], self.rec_fn[r], self.rec_ft[r] = math.nan, 0.0, 0.0
            return
        frames, xs, f6, sole = con.frame.tolist(), con.pos[:, 0].tolist(), self._f6, self.sole
        fz = fx = moment = 0.0
        for i, (g1, g2) in enumerate(geoms):
            if g1 != sole and g2 != sole:
                self.rec_touch[r] = True  # the links' geoms follow the sole's
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            f0, f1, f2 = f6[:3].tolist()
            fr = frames[i]
            # the contact-frame force acts on geom2 along the normal from geom1 to geom2
            sign = -1.0 if g1 == sole else 1.0
            f_z = sign * (fr[2] * f0 + fr[5] * f1 + fr[8] * f2)
            fx += sign * (fr[0] * f0 + fr[3] * f1 + fr[6] * f2)
            fz += f_z
            moment += f_z * xs[i]
        self.rec_fn[r], self.rec_ft[r] = fz, fx
        self.rec_cop[r] = moment / fz - self.Q[j, 0] if fz > 0 else math.nan

    # --- the loop ------------------------------------------------------------------
    def run(self, a: int, b: int, law=None, z=None, zn=None, on_record=None, actuate=None,
            sample=None) -> int:
        """Steps ``a..b``.  A continuous law (see :mod:`lab.sim.engines.mujoco`):
        ``law()`` writes the torques (into ``qfrc_applied`` directly, or into a command
        that ``actuate(j)`` applies) and ``zn``, copied into ``z``; ``on_record(j)``
        keeps its info at a record step; ``sample(j)`` refreshes a held measurement.
        Without a law the torque in ``qfrc_applied`` is held (``actuate(j)`` may move
        it).  Returns the step reached (``b``, or the first bad step)."""
        m, d, k, last = self.m, self.d, self.k, self.n_steps - 1
        qpos, qvel, qc3, tau = d.qpos, d.qvel, d.qfrc_constraint[:3], d.qfrc_applied[self.off :]
        Q, V, T, F, pushed, welded = self.Q, self.V, self.T, self.F, self.pushed, self.welded
        has_z = z is not None and z.size > 0
        forced = bool(np.any(d.xfrc_applied))
        step = mujoco.mj_step
        for j in range(a, b):
            if sample is not None:
                sample(j)
            if law is not None:
                law()
                if has_z:
                    z[:] = zn
            if actuate is not None:
                actuate(j)
            at_record = j % k == 0
            if at_record or welded:
                T[j] = tau
                V[j] = qvel
                if at_record and on_record is not None:
                    on_record(j)
            if pushed[j]:
                self.apply_forces(j)
                forced = True
            elif forced:
                self.clear_forces()
                forced = False
            step(m, d)
            Q[j + 1] = qpos
            if not welded:
                F[j] = qc3
            if (at_record or j == last) and self.after_step(j):
                return j
        V[b] = qvel  # the state reached, for whoever samples it next
        return b
