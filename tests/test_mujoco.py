"""The MuJoCo engine against the lab's: where the two worlds should agree, they do.

Oracles: the lab's own CasADi model (an independent implementation of the same chain:
mass matrix, bias, joint positions), the lab's RK4 engine (with the foot welded, the
two integrators must converge to each other), the foot's moment balance (the CoP of
Eqs. (4)-(5) plus the ankle's height and the foot's weight), and MuJoCo's two routes
to the ground reaction (``mj_contactForce`` per contact, the constraint force on the
foot's joints).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

import controllers
from controllers import registry
from lab.cli import main as cli_main
from lab.core.contact import Contact
from lab.core.disturbances import Impulse, Push
from lab.core.failure import FAILURES, FailureCriteria
from lab.core.mjcf import FOOT_JOINTS, build_spec, mjcf_xml
from lab.core.models import make_model, parse_model
from lab.sim.engines import mujoco as engine
from lab.sim.imperfections import Actuation, Sensing
from lab.sim.simulate import simulate
from lab.sim.trial import Trial


def make_trial(model, ctrl, disturbances=(), *, t_final=1.0, dt=1e-4, contact=None, x0=None,
               criteria=None):
    n = int(round(t_final / dt))
    return Trial(
        model=model,
        controller=ctrl,
        disturbances=tuple(disturbances),
        t_final=t_final,
        dt=dt,
        n_steps=n,
        x0=np.zeros(model.nx) if x0 is None else np.asarray(x0, dtype=float),
        criteria=criteria or FailureCriteria(),
        record_dt=1e-3,
        sensing=Sensing(),
        actuation=Actuation(),
        latency="ideal",
        stop_on_failure=False,
        engine="mujoco",
        contact=contact or Contact(),
    )


# --- the model -----------------------------------------------------------------------


@pytest.mark.parametrize("builder", ["fig4", "table2", "biped"])
def test_mjcf_chain_is_the_labs_chain(builder):
    """Masses, CoM positions and inertias are the ChainParams'; with the foot welded
    MuJoCo's mass matrix, bias forces and joint positions equal the lab's CasADi model
    (an independent derivation) to rounding, which fixes the joints' order and sign."""
    dip = make_model(*parse_model(builder))
    spec = build_spec(dip.params, welded=True)
    m = spec.compile()
    d = mujoco.MjData(m)
    assert m.nq == dip.nq and np.allclose(m.opt.gravity, [0, 0, -dip.g])
    for i, link in enumerate(dip.params.links):
        b = m.body(f"link{i}")
        assert b.mass[0] == link.mass_kg
        assert np.allclose(b.ipos, [0, 0, link.com_frac * link.length_m])
        assert math.isclose(b.inertia[1], link.inertia)  # about y: the planar one
        assert np.allclose(m.joint(f"q{i}").axis, [0, 1, 0])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, v = rng.uniform(-1, 1, dip.nq), rng.uniform(-2, 2, dip.nq)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        # 1e-10: rounding of two ways to sum the same terms (values ~100)
        assert np.allclose(M, dip.mass_matrix(q), atol=1e-10)
        assert np.allclose(d.qfrc_bias, dip.bias(q, v), atol=1e-10)
        tops = d.xpos[[m.body(f"link{i}").id for i in range(1, dip.nq)]][:, [0, 2]]
        assert np.allclose(tops.T, dip.joints(q)[:, 1:-1], atol=1e-12)


def test_mjcf_foot_and_contact():
    """The box's heel and toe are foot_m, its sole ankle_height_m below the ankle, on
    a floor at the sole; friction and solref are the Contact's; three planar joints."""
    c = Contact(foot_mass_kg=2.0, ankle_height_m=0.05, friction=0.7, timeconst_s=0.01)
    params = controllers.registry.default_model("lqr").params
    m = build_spec(params, c, (-0.05, 0.15)).compile()
    sole = m.geom("sole")
    assert np.allclose(sole.size, [0.1, c.foot_width_m / 2, 0.025])
    assert np.allclose(sole.pos, [0.05, 0, -0.025])
    assert np.allclose(sole.solref, [0.01, 1.0]) and sole.friction[0] == 0.7
    assert math.isclose(m.body("foot").mass[0], 2.0)
    assert math.isclose(m.geom("floor").pos[2], -0.05)
    assert [m.joint(i).name for i in range(3)] == list(FOOT_JOINTS)
    # the XML MuJoCo's viewer opens is the same model
    m2 = mujoco.MjModel.from_xml_string(mjcf_xml(params, c, (-0.05, 0.15)))
    assert m2.nq == m.nq and np.allclose(m2.body_mass, m.body_mass)


def test_cli_mjcf_writes_a_loadable_model(tmp_path):
    out = tmp_path / "biped.xml"
    assert cli_main(["mjcf", "biped", "-o", str(out)]) == 0
    assert mujoco.MjModel.from_xml_path(str(out)).nq == 3 + 3
    assert cli_main(["mjcf", "fig4", "--welded", "-o", str(out)]) == 0
    assert mujoco.MjModel.from_xml_path(str(out)).nq == 2
    assert cli_main(["mjcf", "no_such_model"]) == 2


# --- where the two worlds agree ----------------------------------------------------------


def test_welded_foot_converges_to_the_lab_engine(dip, lqr):
    """With the foot welded the two engines integrate the same equations: MuJoCo's
    semi-implicit Euler (first order, the law held over each step) against the lab's RK4
    (error ~dt^4, negligible here).  So the difference must be small at dt = 1e-4 (below
    0.2 % of the peak angle) and halve with the step (first order: ratio 0.5, allowed up
    to 0.6).  A push on the lower link and an impulse pulse on the top one check where
    the forces act."""
    dists = [Impulse(5.0, pulse_s=0.005), Push(60.0, 0.1, link=0, at=0.3, t=0.2)]
    errs = []
    for dt in (1e-4, 5e-5):
        mj = engine.run(make_trial(dip, lqr, dists, dt=dt), welded=True)
        ref = simulate(dip, lqr, dists, t_final=1.0, dt=dt)
        errs.append(np.abs(mj.q - ref.q).max())
        assert mj.meta["engine"] == "mujoco" and mj.failure is None
    peak = np.abs(ref.q).max()
    assert errs[0] < 2e-3 * peak
    assert errs[1] < 0.6 * errs[0]


@pytest.fixture(scope="module")
def free_runs(dip, lqr, copr):
    """lqr at 5 N s and copr at 10 N s (both roll nothing), on the default foot and on
    one twice as stiff, beside the lab engine with the same 5 ms pulse."""
    out = {}
    for name, ctrl, p in (("lqr", lqr, 5.0), ("copr", copr, 10.0)):
        d = Impulse(p, pulse_s=0.005)
        ref = simulate(dip, ctrl, d, t_final=1.0)
        soft = engine.run(make_trial(dip, ctrl, [d]))
        stiff = engine.run(make_trial(dip, ctrl, [d], contact=Contact(timeconst_s=0.001)))
        out[name] = ref, soft, stiff
    return out


@pytest.mark.parametrize("name", ["lqr", "copr"])
def test_free_foot_agrees_within_the_contact_compliance(free_runs, name):
    """On a free foot the joint angles differ from the lab's pinned ankle only through
    the contact's compliance: the soft contact (time constant tau_c) lets the foot rock
    and slide under the changing load, by amounts ~tau_c^2 (a spring of stiffness
    ~m / tau_c^2).  So the difference must shrink at least 3x when tau_c halves (4x for
    tau_c^2), and at the default 2 ms stay within 0.5 % of the peak angle (an earlier
    scratch model: ~0.1 %; a compliance of 2 ms is 0.2 % here)."""
    ref, soft, stiff = free_runs[name]
    assert soft.meta["first_roll_s"] is None and soft.meta["physics"]["failure"] is None
    peak = np.abs(ref.q).max()
    e_soft = np.abs(soft.q - ref.q).max()
    e_stiff = np.abs(stiff.q - ref.q).max()
    assert e_soft < 5e-3 * peak
    assert e_stiff < e_soft / 3


def test_cop_from_contact_forces_is_the_foot_moment_balance(dip, free_runs):
    """The CoP from MuJoCo's contacts equals the foot's moment balance about the ankle,
    ``x_cop = (-tau_0 - h f_x + m_f g x_f) / f_z``: Eqs. (4)-(5) of the joint torques with
    the ankle ``h`` above the sole and the foot's weight at its centre ``x_f`` (the lab's
    ankle sits on a massless foot: ``h = m_f = 0``).  ``f_x, f_z`` are the chain's ground
    reaction of Eq. (4) plus the foot's weight.  What is left is the foot's inertia while
    it rocks by ~1e-5 rad and the contact points' depth (half the ~3 um penetration):
    microns (2.8 um measured); 0.1 mm allows 30x that and is a tenth of the rule's
    ``cop_tol_m``.  (Not so once the CoP reaches the toe and the foot rocks: copr at
    10 N s differs by 9 mm there, the foot's own angular acceleration.)"""
    ref, soft, _ = free_runs["lqr"]
    c = Contact()
    after = soft.t > 0.01  # after the pulse: no push force in the balance
    mf_g = c.foot_mass_kg * dip.g
    for k in np.flatnonzero(after)[::25]:
        fx, fz = dip.grf(soft.q[k], soft.v[k], soft.tau[k])
        cop = (-soft.tau[k, 0] - c.ankle_height_m * fx) / (fz + mf_g)  # x_f = 0: centred foot
        assert abs(soft.cop[k] - cop) < 1e-4
        assert abs(soft.f_normal[k] - (fz + mf_g)) < 0.01 * (fz + mf_g)


def test_two_routes_to_the_ground_reaction_agree(free_runs):
    """The recorded CoP (``mj_contactForce`` at each record) lies inside the monitor's
    per-step extremes (the constraint force on the foot's joints) of the interval it
    opens: the same contact forces, summed two ways.  They differ by where the force
    acts in height: the joints' balance puts it on the floor's surface, MuJoCo's contact
    points sit half the penetration lower (the foot settles ~3 um into the ground), so
    by ``(pen / 2) f_x / f_z``: 1e-5 m allows a penetration of 20 um at ``f_x = f_z``."""
    _, soft, _ = free_runs["copr"]
    m = soft.monitor
    cop = soft.cop[:-1]
    assert np.all(cop >= m["cop_min"] - 1e-5) and np.all(cop <= m["cop_max"] + 1e-5)


def test_rule_never_allows_more_than_physics(dip, copr):
    """A push that the rule loses on real contact forces (copr drives its model's CoP to
    the toe, and the ankle's 2 cm height adds ``h f_x / f_z``) while the foot stays
    down: the rule fails, the physics recovers; the recorded CoP never passes the toe."""
    traj = engine.run(make_trial(dip, copr, [Impulse(10.0, pulse_s=0.005)], t_final=2.0))
    assert traj.failure == "cop"
    assert np.nanmax(traj.cop) <= FailureCriteria().foot_m[1] + 1e-6
    assert traj.meta["max_foot_pitch_rad"] < 1e-3


# --- every controller, and failures ------------------------------------------------------


@pytest.mark.parametrize("name", controllers.available())
def test_every_registry_controller_runs_in_mujoco(name):
    model = registry.default_model(name)
    if not hasattr(model, "params"):  # a robot: its own trial loop (tests/test_humanoid.py)
        pytest.skip(f"{name} is meant for the robot {model.name!r}, not a chain on a box foot")
    ctrl = controllers.make(name, model)
    dflt = ctrl.default_trial() or {}
    trial = make_trial(
        model, ctrl, [Impulse(2.0)], t_final=0.05, x0=dflt.get("x0"), criteria=dflt.get("criteria")
    )
    traj = engine.run(trial)
    assert traj.meta["engine"] == "mujoco"
    assert traj.failure in (None, *FAILURES)
    assert traj.meta["physics"]["failure"] in (None, "falling", "tipping", "sliding", "simulator")
    assert traj.q.shape == (len(traj.t), model.nq) and traj.meta["simulator_failure_s"] is None
    for x in (traj.q, traj.v, traj.tau):
        assert np.isfinite(x).all()
    for key in ("foot_pitch_rad", "foot_slip_m", "foot_lift_m", "heel_contact", "toe_contact"):
        assert key in traj.info


def test_instability_is_a_recorded_failure(dip, lqr):
    """An absurd push makes MuJoCo reset its data: the trial returns, says when, and
    fails (``simulator``, or what failed before the breakdown)."""
    traj = engine.run(make_trial(dip, lqr, [Push(1e12, 0.01)], t_final=0.05))
    assert 0 <= traj.meta["simulator_failure_s"] < 0.05
    assert traj.failure is not None and traj.meta["physics"]["failure"] is not None
    assert "simulator" in (traj.failure, traj.meta["physics"]["failure"])
    assert any("unstable" in w for w in traj.meta["mujoco_warnings"])


def test_bad_input_names_the_key(dip, lqr):
    with pytest.raises(ValueError, match="foot_mass_kg"):
        Contact(foot_mass_kg=-1.0)
    with pytest.raises(ValueError, match="timeconst_s"):
        engine.run(make_trial(dip, lqr, dt=1e-3, contact=Contact(timeconst_s=1.5e-3)))
    with pytest.raises(ValueError, match="foot_m"):
        build_spec(dip.params, foot_m=(0.1, 0.2))
    with pytest.raises(ValueError, match="welded"):
        engine.run(make_trial(dip, lqr, t_final=0.01), welded="yes")
    with pytest.raises(ValueError, match="pulse_s"):
        Impulse(1.0, pulse_s=0.0)


# --- the impulse as a pulse, in the lab engine -------------------------------------------


def test_impulse_pulse_carries_the_whole_impulse_and_tends_to_the_jump(dip, lqr):
    """``pulse_s``: a constant force whose steps add up to the impulse exactly, even
    when the pulse starts inside a step; as the pulse shortens the lab engine's trial
    tends to the instantaneous jump's (by O(pulse_s): the pulse's centre is pulse_s / 2
    late, so 10x shorter must be at least 5x closer)."""
    f, p = Impulse(8.0, t=0.00025, pulse_s=0.0013).per_step(100, 1e-4)
    assert math.isclose(f.sum() * 1e-4, 8.0, rel_tol=1e-12) and not p.any()
    jump = simulate(dip, lqr, Impulse(8.0), t_final=0.5)
    errs = [
        np.abs(simulate(dip, lqr, Impulse(8.0, pulse_s=s), t_final=0.5).q - jump.q).max()
        for s in (0.01, 0.001)
    ]
    assert errs[1] < errs[0] / 5


@pytest.mark.parametrize(
    "name, sensing, actuation, latency",
    [
        ("lqr", Sensing(delay_s=0.002), Actuation(), "ideal"),
        ("lqr", Sensing(), Actuation(torque_limit_Nm=300.0, lag_s=0.01), "one_period"),
        ("clqr", Sensing(), Actuation(torque_limit_Nm=300.0, lag_s=0.01), "one_period"),
    ],
)
def test_imperfect_trials_follow_the_lab_engine(dip, name, sensing, actuation, latency):
    """The same latency model and imperfections as the lab engine: with the foot welded
    a delayed, lagged, limited trial agrees with the lab's to the integrators' accuracy
    (0.5 % of the peak angle: the welded bound above, plus the actuator lag integrated by
    explicit Euler here and RK4 there)."""
    ctrl = controllers.make(name, dip)
    dist = Impulse(6.0, pulse_s=0.005)
    trial = make_trial(dip, ctrl, [dist], t_final=0.6)
    trial = dataclasses.replace(trial, sensing=sensing, actuation=actuation, latency=latency)
    mj = engine.run(trial, welded=True)
    ref = simulate(
        dip, ctrl, dist, t_final=0.6, sensing=sensing, actuation=actuation, latency=latency
    )
    assert mj.t.shape == ref.t.shape
    assert np.abs(mj.q - ref.q).max() < 5e-3 * np.abs(ref.q).max()


def test_stop_on_failure_ends_a_sampled_trial_without_a_verdict_of_recovery(dip):
    """``stop_on_failure``: a sampled trial ends at the period the rule fails in; the
    rest is not simulated (NaN), and the physics does not claim a recovery it never saw."""
    ctrl = controllers.make("clqr", dip)
    trial = dataclasses.replace(
        make_trial(dip, ctrl, [Impulse(12.0, pulse_s=0.005)], t_final=1.0), stop_on_failure=True
    )
    traj = engine.run(trial)
    assert traj.failure == "cop" and traj.failure_time < 0.5
    assert np.isnan(traj.q[-1]).all()
    physics = traj.meta["physics"]
    assert physics["failure"] is not None or physics["detail"].startswith("not judged")
