"""lab.core.humanoid and lab.sim.engines.mujoco_robot: TALOS built from the installed
example-robot-data, its numbers against the URDF read independently (XML parsed
here) and against statics, the fitted template, and the robot's trial loop."""

import math
import pickle
import xml.etree.ElementTree as ET
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from controllers.base import Command
from lab.core.contact import Contact
from lab.core.disturbances import Impulse
from lab.core.failure import FailureCriteria
from lab.core.humanoid import fit_template, lipm_ankle_bound, package_share, talos
from lab.core.models import build_model
from lab.sim.engines import mujoco_robot
from lab.sim.imperfections import Actuation, Sensing
from lab.sim.trial import Trial

G = 9.81


@pytest.fixture(scope="module")
def robot():
    return talos()


@pytest.fixture(scope="module")
def urdf():
    """The URDF's XML, read here without the lab's loader."""
    path = f"{package_share()}/robots/talos_data/robots/talos_reduced_box.urdf"
    return ET.parse(path).getroot()


def _urdf_masses(root) -> dict[str, float]:
    return {
        link.get("name"): float(link.find("inertial/mass").get("value"))
        for link in root.findall("link")
        if link.find("inertial/mass") is not None
    }


def _urdf_subtree(root, top: str) -> set[str]:
    """The links at and below ``top`` in the URDF's joint tree."""
    children: dict[str, list[str]] = {}
    for joint in root.findall("joint"):
        children.setdefault(joint.find("parent").get("link"), []).append(
            joint.find("child").get("link")
        )
    out, todo = set(), [top]
    while todo:
        link = todo.pop()
        out.add(link)
        todo += children.get(link, [])
    return out


def test_sizes_and_masses_equal_the_urdf_read_independently(robot, urdf):
    masses = _urdf_masses(urdf)
    n = robot.numbers
    assert (robot.nq, robot.nv, robot.nu) == (39, 38, 32)  # a scratch load of the URDF
    # 1e-9 kg: the same numbers summed in another order (the compiled model's are floats
    # of the URDF's decimals); balanceinertia changes inertias, never masses
    assert n["mass_kg"] == pytest.approx(sum(masses.values()), abs=1e-9)
    assert n["mass_kg"] == pytest.approx(90.27, abs=5e-3)  # 90.27 kg, as a scratch load measured
    legs = _urdf_subtree(urdf, "leg_left_1_link") | _urdf_subtree(urdf, "leg_right_1_link")
    assert n["legs_mass_kg"] == pytest.approx(sum(masses.get(b, 0.0) for b in legs), abs=1e-9)
    assert n["legs_mass_kg"] == pytest.approx(35.15, abs=5e-3)


def test_motors_sit_at_the_urdf_effort_limits(robot, urdf):
    effort = {
        j.get("name"): float(j.find("limit").get("effort"))
        for j in urdf.findall("joint")
        if j.get("type") == "revolute"
    }
    m = robot.mj
    for i in range(robot.nu):
        name = m.joint(m.actuator_trnid[i, 0]).name
        assert tuple(m.actuator_ctrlrange[i]) == (-effort[name], effort[name])
    # the URDF's efforts: ankle and hip pitch 160, knee 300, torso 78 N m
    for joint, limit in (("leg_left_5_joint", 160), ("leg_left_3_joint", 160),
                         ("leg_left_4_joint", 300), ("torso_2_joint", 78)):
        assert effort[joint] == limit
    assert robot.numbers["hip_torque_limit_Nm"] == 320.0


def test_soles_flat_at_rest_and_the_cm_where_the_issue_measured_it(robot):
    m = robot.mj
    d = mujoco.MjData(m)
    d.qpos[:] = robot.rest_state[: m.nq]
    mujoco.mj_forward(m, d)
    for g in robot.sole_geoms():
        sx, sy, sz = m.geom_size[g]
        assert (2 * sx, 2 * sy) == pytest.approx((0.21, 0.13), abs=1e-9)  # the URDF's boxes
        R = d.geom_xmat[g].reshape(3, 3)
        corners = d.geom_xpos[g] + np.array(
            [[a * sx, b * sy, -sz] for a in (1, -1) for b in (1, -1)]
        ) @ R.T
        # 1e-9 m: flat is exact in the posture (hip + knee + ankle pitch sum to zero)
        assert corners[:, 2] == pytest.approx(0.0, abs=1e-9)
    n = robot.numbers
    # a scratch load of the URDF, to its last digit: 0.905 m, 0.110 m and 0.100 m
    assert n["com_height_m"] == pytest.approx(0.905, abs=1.5e-3)
    assert n["toe_m"] == pytest.approx(0.110, abs=1e-3)
    assert -n["heel_m"] == pytest.approx(0.100, abs=1e-3)
    assert n["toe_m"] - n["heel_m"] == pytest.approx(0.21, abs=1e-9)  # CM between them


def test_template_fit_keeps_mass_and_cm_height_exactly(robot):
    p = fit_template(robot)
    n = robot.numbers
    # 1e-9: the fit is exact by construction; the lab's own chain model (CasADi, an
    # independent path) must give the same CM height at upright rest
    assert p.total_mass_kg == pytest.approx(n["mass_kg"], abs=1e-9)
    assert p.links[0].mass_kg == pytest.approx(n["legs_mass_kg"], abs=1e-9)
    com = build_model(p).com(np.zeros(2))
    assert com[1] == pytest.approx(n["com_height_m"], abs=1e-9)
    assert com[0] == pytest.approx(0.0, abs=1e-12)
    assert p.meta["foot_m"] == (n["heel_m"], n["toe_m"])
    assert p.meta["hip_torque_limit_Nm"] == 320.0
    assert p.links[0].length_m < n["com_height_m"] < p.height_m  # hip below CM, head above
    # the template is pushed where the robot is: at the torso's CM height
    at = p.links[0].length_m + p.meta["push_at"] * p.links[1].length_m
    assert at == pytest.approx(n["push_height_m"], abs=1e-9)


def test_lipm_ankle_bound_is_m_w_d(robot):
    # the robot's numbers: 90.27 kg, w = sqrt(9.81 / 0.905), d = 0.110 / 0.100 m
    assert lipm_ankle_bound(robot, 1) == pytest.approx(32.8, abs=0.1)
    assert lipm_ankle_bound(robot, -1) == pytest.approx(29.6, abs=0.1)
    n = robot.numbers
    w = math.sqrt(G / n["com_height_m"])
    assert lipm_ankle_bound(robot, 1) == pytest.approx(n["mass_kg"] * w * n["toe_m"], rel=1e-12)
    with pytest.raises(ValueError, match="direction = 0"):
        lipm_ankle_bound(robot, 0)


def test_robot_pickles_without_its_model(robot):
    other = pickle.loads(pickle.dumps(robot))
    assert other.nq == robot.nq and np.array_equal(other.rest_state, robot.rest_state)


# --- the trial loop ------------------------------------------------------------------


class JointPD:
    """Joint PD about the start posture plus MuJoCo's bias forces (no balance)."""

    kind = "sampled"

    def __init__(self, robot, kp=1e4, kd=100.0, period_s=1e-3, status=0):
        self.model, self.period_s, self.kp, self.kd, self.status = robot, period_s, kp, kd, status
        self.m = robot.mj
        self.d = mujoco.MjData(self.m)
        self.dofs = robot.actuated_dofs
        self.qadr = self.m.jnt_qposadr[self.m.actuator_trnid[:, 0]]

    def reset(self, x0):
        self.qref = x0[self.qadr].copy()

    def control(self, t, x):
        m, d = self.m, self.d
        d.qpos[:], d.qvel[:] = x[: m.nq], x[m.nq :]
        mujoco.mj_forward(m, d)
        u = d.qfrc_bias[self.dofs] + self.kp * (self.qref - x[self.qadr])
        u -= self.kd * x[m.nq :][self.dofs]
        return Command(u, {"status": self.status, "solve_us": 1.0})


def _trial(robot, ctrl, dists=(), t_final=3.0, dt=5e-4, stop=False, latency="ideal"):
    return Trial(
        model=robot, controller=ctrl, disturbances=tuple(dists), t_final=t_final, dt=dt,
        n_steps=int(round(t_final / dt)), x0=robot.rest_state, criteria=FailureCriteria(),
        record_dt=1e-3, sensing=Sensing(), actuation=Actuation(), latency=latency,
        stop_on_failure=stop, engine="mujoco", contact=Contact(pulse_s=0.01),
    )


@pytest.fixture(scope="module")
def standing(robot):
    return mujoco_robot.run(_trial(robot, JointPD(robot)))


def test_joint_pd_stands_three_seconds_with_both_soles_flat(robot, standing):
    tr = standing
    assert tr.failure is None and tr.meta["physics"]["failure"] is None
    assert tr.meta["engine"] == "mujoco"
    assert tr.meta["first_roll_s"] is None  # no sole corner lifted 1 mm
    assert tr.meta["max_foot_pitch_rad"] < 1e-2
    assert tr.q.shape == (3001, 39) and tr.tau.shape == (3001, 32)
    # statics: the floor carries the weight, and the CoP sits under the CM (1 % and
    # 5 mm: the PD still sways by millimetres, and the contact is soft)
    mg = robot.numbers["mass_kg"] * G
    assert tr.f_normal[-1] == pytest.approx(mg, rel=1e-2)
    assert tr.cop[-1] == pytest.approx(tr.com[-1, 0], abs=5e-3)
    assert tr.info["fz_left_N"][-1] + tr.info["fz_right_N"][-1] == pytest.approx(tr.f_normal[-1])
    assert np.abs(tr.com[:, 0] - tr.com[0, 0]).max() < 1e-2
    frame = tr.to_frame(every=10)  # what a study's store keeps of a trajectory
    assert len(frame) == 301 and {"cop_left_x_m", "push_x_N", "solve_us"} <= set(frame)


def test_push_obeys_the_momentum_balance(robot):
    """m dv_cm = p + the floor's horizontal impulse, both from independent records
    (the state's CM against MuJoCo's contact forces)."""
    p = 15.0
    tr = mujoco_robot.run(_trial(robot, JointPD(robot), [Impulse(p, t=0.1)], t_final=0.3))
    m = robot.numbers["mass_kg"]
    dt = tr.t[1] - tr.t[0]
    vcm = np.gradient(tr.com[:, 0], dt)
    a, b = 95, 125  # 5 ms before the 10 ms pulse to 15 ms after it
    floor = np.trapezoid(tr.f_tangent[a : b + 1], dx=dt)
    # 1 %: the CM rate is a central difference of 1 ms records, the impulse a trapezoid
    assert m * (vcm[b] - vcm[a]) == pytest.approx(p + floor, rel=1e-2)
    assert vcm[b] > vcm[a]  # forward


def test_large_push_is_a_physics_failure_and_stops_early(robot):
    tr = mujoco_robot.run(_trial(robot, JointPD(robot), [Impulse(90.0)], t_final=2.0, stop=True))
    assert tr.failure in mujoco_robot.PHYSICS_FAILURES
    assert tr.failure_time < 2.0 and np.isnan(tr.q[-1]).all()  # not simulated after it


def test_solver_status_is_a_recorded_failure_not_an_exception(robot):
    tr = mujoco_robot.run(_trial(robot, JointPD(robot, status=3), t_final=0.1))
    assert tr.failure == "solver" and tr.failure_time == 0.0


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(latency="one_period"), "latency = 'one_period'"),
        (dict(dt=3e-4), "period_s = 0.001 is not allowed with dt = 0.0003"),
        (dict(dists=[Impulse(1.0, link=0)]), "link = 0 is not allowed"),
    ],
)
def test_bad_trials_are_refused_by_name(robot, change, match):
    with pytest.raises(ValueError, match=match):
        mujoco_robot.run(_trial(robot, JointPD(robot), t_final=0.01, **change))


def test_continuous_controller_is_refused(robot):
    class Continuous:
        kind = "continuous"
        model = robot

    with pytest.raises(ValueError, match="sampled controller"):
        mujoco_robot.run(_trial(robot, Continuous(), t_final=0.01))


def test_robot_gif_from_the_recorded_positions(robot, standing, tmp_path):
    from PIL import Image

    from lab.reports import robot_anim

    res = robot_anim.render(robot, standing, tmp_path / "stand.gif", fps=2)
    assert res["frames"] == 7  # every 0.5 s of the 3 s record, both ends included
    assert res["renderer"] in ("mujoco-egl", "matplotlib")
    im = Image.open(res["path"])
    assert im.n_frames == 7 and im.size == (robot_anim.WIDTH, robot_anim.HEIGHT)
    # the fallback draws too: a frame is not one flat colour
    frame = robot_anim.frames_sagittal(robot, standing.q[:1])[0]
    assert frame.shape == (robot_anim.HEIGHT, robot_anim.WIDTH, 3) and frame.std() > 1


def test_study_bisection_brackets_a_known_threshold():
    from studies import humanoid_fig6 as study

    def edge(p):  # survival up to 12.34 N s, the failure named above it
        return None if p <= 12.34 else "falling"

    lo, hi, why = study.bisect(edge, 40.0, 0.5)
    assert lo <= 12.34 < hi and hi - lo <= 0.5 and why == "falling"
    lo, hi, why = study.bisect(lambda p: "tipping", 40.0, 0.5)  # fails standing
    assert math.isnan(lo) and hi == 0.0 and why == "tipping"
    assert study.bisect(lambda p: None, 40.0, 0.5)[0] == 40.0  # survived the whole bracket
    with pytest.raises(ValueError, match="study = 'nope'"):
        study.run("nope")


def test_study_declares_what_the_python_study_loader_reads(robot):
    from studies import humanoid_fig6 as study

    assert set(study.STUDIES) == {"humanoid-fig6"} and study.MODEL == "double_pendulum"
    assert study.FOOT_M == robot.template_foot_m
    assert {"controller", "direction", "max_impulse_Ns", "template_max_impulse_Ns",
            "lipm_ankle_bound_Ns", "solve_us_p99", "realtime", "first_failure"} <= set(
        study.COLUMNS
    )


def test_the_lab_default_start_is_the_robot_at_rest(robot):
    trial = _trial(robot, JointPD(robot), t_final=0.01)
    tr = mujoco_robot.run(replace(trial, x0=np.zeros(robot.nx)))
    assert np.array_equal(tr.q[0], robot.rest_state[: robot.nq])


def test_fig6_bars_draw_both_directions(tmp_path):
    import pandas as pd

    from lab.reports import robot_anim

    table = pd.DataFrame(
        [
            dict(controller=c, direction=d, max_impulse_Ns=v, template_max_impulse_Ns=v + 1,
                 lipm_ankle_bound_Ns=30.0, template_bound_Ns=float("nan"))
            for c, v in (("lqr", 20.0), ("copr", 28.0)) for d in ("forward", "backward")
        ]
    )
    out = robot_anim.fig6_bars(table, tmp_path / "bars.png")
    assert out.stat().st_size > 1000
