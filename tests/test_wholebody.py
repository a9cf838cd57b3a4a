"""The whole-body controller on TALOS: its QP against MuJoCo's own inverse dynamics, the
template map against the template's own kinematics, standing still, and its refusals.

The trial loop here is a minimal one of its own (``mj_step`` at the model's timestep,
the controller at its period, the torque held between samples), independent of the
lab's robot engine (``lab.sim.engines.mujoco_robot``), which the slow test also runs.
"""

import copy
import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import controllers  # noqa: E402
import lab  # noqa: E402
from controllers.wholebody import WholeBody  # noqa: E402
from lab.core.humanoid import talos  # noqa: E402

FRICTION = 0.7


@pytest.fixture(scope="module")
def robot():
    return talos()


@pytest.fixture(scope="module")
def ctrl(robot):
    return WholeBody(robot, "copr", friction=FRICTION)


def feet_jacobian(robot, d):
    J = []
    for body, _ in robot.sole_corners_local():
        jp, jr = np.zeros((3, robot.nv)), np.zeros((3, robot.nv))
        mujoco.mj_jacBody(robot.mj, d, jp, jr, body)
        J += [jp, jr]
    return np.vstack(J)


def random_state(robot, seed):
    """The rest posture perturbed (joints within 0.05 rad, base pitch and roll within
    0.03 rad) with random velocities that leave both feet still."""
    rng = np.random.default_rng(seed)
    m = robot.mj
    x = robot.rest_state.copy()
    x[7 : m.nq] += rng.uniform(-0.05, 0.05, m.nq - 7)
    half = rng.uniform(-0.015, 0.015, 2)
    x[3:7] = [math.cos(half[0]) * math.cos(half[1]), math.sin(half[0]), math.sin(half[1]), 0.0]
    x[3:7] /= np.linalg.norm(x[3:7])
    d = mujoco.MjData(m)
    d.qpos[:] = x[: m.nq]
    mujoco.mj_forward(m, d)
    J = feet_jacobian(robot, d)
    v = rng.normal(0.0, 0.3, m.nv)
    x[m.nq :] = v - np.linalg.pinv(J) @ (J @ v)
    return x


def unconstrained_copy(robot):
    """A copy of the robot's model with the constraint solver off, so that
    ``mj_inverse`` returns ``M qacc + qfrc_bias - qfrc_passive`` alone."""
    m = copy.deepcopy(robot.mj)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qp_solution_satisfies_the_equations_of_motion_to_round_off(robot, ctrl, seed):
    x = random_state(robot, seed)
    ctrl.reset(robot.rest_state)
    cmd = ctrl.control(0.0, x)
    assert cmd.info["qp_status"] == 0
    sol = ctrl.last_solution
    m = unconstrained_copy(robot)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = x[: m.nq], x[m.nq :]
    d.qacc[:] = sol.qdd
    mujoco.mj_inverse(m, d)  # MuJoCo's recursive Newton-Euler: an independent M qdd + h
    generalised = np.zeros(m.nv)
    generalised[robot.actuated_dofs] = sol.tau
    bodies = [b for b, c in robot.sole_corners_local() for _ in c]
    for body, point, f in zip(bodies, sol.corners_m, sol.forces_N, strict=True):
        jp = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, None, point, body)
        generalised += jp.T @ f
    # round-off: terms of ~1e3 N summed over 38 rows, so a few 1e-10 N; 1e-7 leaves room
    np.testing.assert_allclose(d.qfrc_inverse, generalised, rtol=0, atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qp_solution_keeps_friction_unilateral_torque_limits_and_still_feet(robot, ctrl, seed):
    x = random_state(robot, seed)
    ctrl.reset(robot.rest_state)
    ctrl.control(0.0, x)
    sol = ctrl.last_solution
    f = sol.forces_N
    # OSQP stops at a primal residual of eps_abs + eps_rel |Ax| = eps (1 + ~1e3 N), and
    # the exact recomputation of the base accelerations moves the torque rows by as much
    # again: 2 eps (1 + 1e3) bounds both (0.2 N at the default 1e-4); a violation of the
    # model would be of the order of the forces
    eps = ctrl.qp.eps
    tol = 2 * eps * (1 + 1e3)
    assert np.all(f[:, 2] >= -tol)
    assert np.all(np.abs(f[:, 0]) <= FRICTION * f[:, 2] + tol)
    assert np.all(np.abs(f[:, 1]) <= FRICTION * f[:, 2] + tol)
    assert np.all(np.abs(sol.tau) <= robot.effort_Nm + tol)
    # the feet's accelerations, from MuJoCo's own forward recursion at qacc = qdd
    m = unconstrained_copy(robot)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = x[: m.nq], x[m.nq :]
    mujoco.mj_forward(m, d)
    d.qacc[:] = sol.qdd
    mujoco.mj_rnePostConstraint(m, d)
    for body, _ in robot.sole_corners_local():
        acc = np.zeros(6)
        mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_BODY, body, acc, 0)
        acc[3:] += m.opt.gravity  # MuJoCo's body accelerations carry -gravity
        # the feet rows hold to the solver's tolerance, and the exact recomputation of
        # the base accelerations moves them by as much again: eps (1 + |rhs| ~ 10) twice,
        # with a factor 5 of room: 100 eps [m/s^2, rad/s^2]
        np.testing.assert_allclose(acc, 0.0, atol=100 * eps)


def test_osqp_and_clarabel_agree(robot):
    x = random_state(robot, 3)
    sols = []
    for solver in ("osqp", "clarabel"):
        c = WholeBody(robot, "copr", qp_solver=solver, qp_eps=1e-9, qp_max_iter=100_000)
        c.control(0.0, x)
        sols.append(c.last_solution)
    a, b = sols
    # the accelerations and the net contact force are fixed by the tasks' weights; the
    # split of the force between the corners only by the small force regulariser, so
    # the torques (which carry that split) are not compared.  Solved to 1e-9 the two
    # agree within ~1e-5 rad/s^2 on accelerations of ~60 (1e-3 at 1e-7): 1e-4 and
    # 1e-2 N leave a decade of room.
    np.testing.assert_allclose(a.qdd, b.qdd, atol=1e-4)
    np.testing.assert_allclose(a.forces_N.sum(axis=0), b.forces_N.sum(axis=0), atol=1e-2)


def test_template_state_is_the_templates_own_cm_and_upper_link(robot, ctrl):
    """The map's q gives, through the template's own kinematics, the robot's CM (from
    MuJoCo) ahead of the ankle and the torso's pitch; its v is the rate of its q."""
    ctrl.reset(robot.rest_state)
    m = robot.mj
    d = mujoco.MjData(m)
    d.qpos[:] = robot.rest_state[: m.nq]
    mujoco.mj_forward(m, d)
    ankle_x = d.subtree_com[0][0]  # the template's ankle: the rest CM's ground point
    np.testing.assert_allclose(ctrl.template_state(robot.rest_state), 0.0, atol=1e-12)
    x = random_state(robot, 4)
    xt = ctrl.template_state(x)
    d.qpos[:] = x[: m.nq]
    mujoco.mj_forward(m, d)
    torso = d.xmat[m.body("torso_2_link").id].reshape(3, 3)
    tmodel = ctrl.template.model
    np.testing.assert_allclose(tmodel.com(xt[:2])[0], d.subtree_com[0][0] - ankle_x, atol=1e-12)
    assert math.isclose(xt[0] + xt[1], math.atan2(torso[0, 2], torso[2, 2]), abs_tol=1e-12)
    dt = 1e-6
    qpos = x[: m.nq].copy()
    mujoco.mj_integratePos(m, qpos, x[m.nq :], dt)
    xt2 = ctrl.template_state(np.concatenate([qpos, x[m.nq :]]))
    # a forward difference over 1 us: error ~ dt * qdd ~ 1e-6 rad/s
    np.testing.assert_allclose((xt2[:2] - xt[:2]) / dt, xt[2:], atol=1e-4)


def run_trial(robot, ctrl, duration_s, impulse_Ns=0.0, t_push_s=0.1, pulse_s=0.01):
    """(max CM displacement [m], fell, fewest sole-floor contacts after 10 ms, final CM
    displacement [m]) over a trial from rest, a force pulse of ``impulse_Ns`` over
    ``pulse_s`` at the torso's CoM from ``t_push_s``."""
    m = robot.mj
    d = mujoco.MjData(m)
    x0 = robot.rest_state
    d.qpos[:] = x0[: m.nq]
    ctrl.reset(x0)
    mujoco.mj_forward(m, d)
    cm0 = d.subtree_com[0].copy()
    every = round(ctrl.period_s / m.opt.timestep)
    torso = m.body("torso_2_link").id
    worst, fewest = 0.0, 8
    for k in range(round(duration_s / m.opt.timestep)):
        t = k * m.opt.timestep
        if k % every == 0:
            cmd = ctrl.control(t, np.concatenate([d.qpos, d.qvel]))
            d.ctrl[:] = cmd.u
        push = t_push_s <= t < t_push_s + pulse_s
        d.xfrc_applied[torso, 0] = impulse_Ns / pulse_s if push else 0.0
        mujoco.mj_step(m, d)
        worst = max(worst, float(np.linalg.norm(d.subtree_com[0] - cm0)))
        if t >= 0.01:
            fewest = min(fewest, d.ncon)
        if d.subtree_com[0][2] < cm0[2] - 0.3:
            return worst, True, fewest, worst
    return worst, False, fewest, float(np.linalg.norm(d.subtree_com[0] - cm0))


@pytest.mark.parametrize("template", ["copr", "lqr", "clqr"])  # continuous and sampled
def test_with_no_push_the_robot_stands_still(robot, template):
    ctrl = WholeBody(robot, template)
    worst, fell, fewest, _ = run_trial(robot, ctrl, 0.5)
    assert not fell
    assert worst < 2e-3  # the required bound: the CM moves less than 2 mm
    assert fewest == 8  # every corner of both soles stays on the floor (a box: 4 each)


def test_a_template_for_another_model_is_refused_before_running(robot):
    with pytest.raises(ValueError, match=r"template = .* nq = 3.*double pendulum"):
        WholeBody(robot, controllers.make("lqr", lab.planar_biped()))
    with pytest.raises(ValueError, match="qp_solver = 'proxqp' is not allowed: choose one of"):
        WholeBody(robot, "copr", qp_solver="proxqp")
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['kCoP'\]"):
        WholeBody(robot, "copr", template_params={"kCoP": 1.0})
    with pytest.raises(ValueError, match=r"period_s = 0.5 is not allowed: it must lie in"):
        WholeBody(robot, "copr", period_s=0.5)
    with pytest.raises(ValueError, match=r"x of shape \(4,\) is not allowed: it must be 77"):
        WholeBody(robot, "copr").control(0.0, np.zeros(4))


def test_a_qp_failure_is_a_status_and_a_safe_torque(robot):
    ctrl = WholeBody(robot, "copr", qp_max_iter=1)  # one ADMM iteration cannot converge
    cmd = ctrl.control(0.0, random_state(robot, 5))
    assert cmd.info["qp_status"] != 0
    assert np.all(np.isfinite(cmd.u)) and np.all(np.abs(cmd.u) <= robot.effort_Nm)
    assert cmd.info["solve_us"] > 0


@pytest.mark.slow
def test_copr_on_the_robot_survives_0_85_of_the_ankle_bound_forward(robot):
    """The goal: 0.85 of the linear inverted pendulum's ``m w d`` (about 28 N s),
    a 10 ms pulse at the torso, and the robot back within 5 cm of where it stood."""
    impulse = 0.85 * robot.lipm_ankle_bound_Ns(+1)
    _, fell, _, final = run_trial(robot, WholeBody(robot, "copr"), 2.5, impulse)
    assert not fell
    assert final < 0.05


@pytest.mark.slow
def test_copr_survives_0_85_of_the_ankle_bound_forward_in_the_lab_engine(robot):
    """The same goal through the lab's robot engine and its physics verdict."""
    from lab.core.contact import Contact
    from lab.core.disturbances import Impulse
    from lab.core.failure import FailureCriteria
    from lab.sim.engines import mujoco_robot
    from lab.sim.imperfections import Actuation, Sensing
    from lab.sim.trial import Trial

    impulse = 0.85 * robot.lipm_ankle_bound_Ns(+1)
    trial = Trial(
        model=robot, controller=WholeBody(robot, "copr"), disturbances=(Impulse(impulse, t=0.2),),
        t_final=3.0, dt=5e-4, n_steps=6000, x0=robot.rest_state, criteria=FailureCriteria(),
        record_dt=1e-3, sensing=Sensing(), actuation=Actuation(), latency="ideal",
        stop_on_failure=True, engine="mujoco", contact=Contact(pulse_s=0.01),
    )
    tr = mujoco_robot.run(trial)
    assert tr.failure is None, tr.meta.get("physics")
