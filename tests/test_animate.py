"""lab.reports.animate: stick figures, the foot, the CoP dot that turns red on an edge,
drawn from stored trajectories only (lab.cli.animate runs the study first).

Oracles: hand-computed joint positions of a double pendulum, the recorded joints of
a tracking frame, and the pixels of the written GIF (red appears exactly in the
frames whose CoP is on an edge).  A simulator that raises proves nothing simulates.
"""

import argparse
import math

import numpy as np
import pandas as pd
import pytest
from PIL import Image

import controllers
import lab
from lab.cli import animate as cli_animate
from lab.reports import animate as A


@pytest.fixture(scope="module")
def dip():
    return lab.double_pendulum()  # Fig. 4: 1 m + 1 m


Q = np.array([[0.0, 0.0], [0.1, 0.3], [0.2, -0.4], [-0.1, 0.5]])  # [rad] four frames
COP = np.array([0.0, 0.05, 0.0995, -0.15])  # [m] inside, inside, on the toe, past the heel


def hand_joints(q):
    """Ankle, hip, head of Fig. 4's pendulum: x = sum L sin(phi), z = sum L cos(phi)."""
    phi1, phi2 = q[0], q[0] + q[1]
    hip = np.array([math.sin(phi1), math.cos(phi1)])
    return np.array([[0.0, 0.0], hip, hip + [math.sin(phi2), math.cos(phi2)]]).T


@pytest.fixture(scope="module")
def panel(dip):
    t = np.arange(4) * 0.1
    return A.Panel((A.body(dip, t, Q, COP, A.DARK_BLUE, "copr", t),), "test")


def test_on_edge_uses_the_failure_slack():
    # 1 mm: FailureCriteria.cop_tol_m; a clamped CoP sits within it
    cop = [-0.2, -0.1, -0.0991, -0.0989, 0.0, 0.0989, 0.0991, 0.1, 0.3]
    expected = [True, True, True, False, False, False, True, True, True]
    assert A.on_edge(cop).tolist() == expected


def test_bodies_are_the_models_joints(panel):
    b = panel.bodies[0]
    for k, q in enumerate(Q):
        np.testing.assert_allclose(b.joints[k], hand_joints(q), atol=1e-12)  # rounding


def test_frames_draw_the_pose_and_colour_the_cop(panel):
    anim = A.Animator([panel], np.arange(4) * 0.1)
    try:
        for k in range(4):
            anim.update(k)
            line, dot = anim.lines[0][0], anim.dots[0][0]
            np.testing.assert_allclose(np.vstack(line.get_data()), hand_joints(Q[k]), atol=1e-12)
            assert dot.get_xdata()[0] == COP[k]
            assert dot.get_color() == (A.EDGE_COLOR if k >= 2 else A.DARK_BLUE)
    finally:
        anim.close()


def red_pixels(img) -> int:
    a = np.asarray(img.convert("RGB")).astype(int)
    return int(((a[..., 0] > 200) & (a[..., 1] < 60) & (a[..., 2] < 60)).sum())


def test_gif_has_one_frame_per_time_and_red_only_on_the_edge(panel, tmp_path):
    path = A.write_gif([panel], np.arange(4) * 0.1, tmp_path / "t.gif", fps=10)
    img = Image.open(path)
    assert img.format == "GIF" and img.n_frames == 4
    reds = []
    for k in range(4):
        img.seek(k)
        reds.append(red_pixels(img))
    assert reds[0] == reds[1] == 0  # nothing else in the figure is red
    assert reds[2] > 10 and reds[3] > 10  # the dot: ~7 px across


def test_frame_times_follow_fps_and_speed():
    ft = A.frame_times(2.0, fps=20, speed=0.5)
    np.testing.assert_allclose(np.diff(ft), 0.025)  # 0.5 simulated s per GIF s at 20 fps
    assert ft[0] == 0.0 and ft[-1] == pytest.approx(2.0)


def test_fig7_is_skipped_with_a_message_without_clqr(monkeypatch, capsys, tmp_path):
    names = [n for n in controllers.available() if n != "clqr"]
    monkeypatch.setattr(controllers, "available", lambda: names)
    assert cli_animate.animate("fig7", tmp_path, results=tmp_path / "results") is None
    assert "clqr" in capsys.readouterr().out
    assert not (tmp_path / "fig7.gif").exists()
    assert not (tmp_path / "results").exists()  # nothing ran


def test_each_figure_draws_its_study():
    assert {k: A.study_of(k) for k in A.FIGURES} == {
        "fig7": "paper-fig9",
        "fig8": "paper-fig5",
        "fig13-14": "paper-fig13-14",
        "fig15": "paper-fig15",
    }
    assert A.study_of("paper-fig7") == "paper-fig9" and A.study_of("beyond-fig5") == "beyond-fig5"


def pose_frame(q, cop, t=None, **extra):
    t = np.arange(len(q)) * 0.1 if t is None else t
    cols = {"t_s": t, **{f"q{i}_rad": q[:, i] for i in range(q.shape[1])}, "cop_m": cop}
    return pd.DataFrame({**cols, **extra})


class FakeStore:
    """What the reports read from a store: trajectory(key) -> frame or None."""

    def __init__(self, frames):
        self.frames = frames

    def trajectory(self, key):
        return self.frames.get(key)


@pytest.fixture
def no_simulation(monkeypatch):
    """Any simulation during the test fails it."""
    from lab.sim import rollout, simulate

    def refuse(*a, **k):
        raise AssertionError("a report simulated")

    monkeypatch.setattr(simulate, "simulate", refuse)
    monkeypatch.setattr(rollout, "step_function", refuse)


def test_a_grid_study_is_drawn_from_its_stored_frames(tmp_path, no_simulation):
    """paper-fig9's two controllers: one panel each, the poses of the stored frames,
    Fig. 7's colours; the second disturbance of a controller is not drawn."""
    from lab.engine import study as S

    st = S.load("paper-fig9")
    table = pd.DataFrame(
        [
            {
                "controller": "clqr",
                "variant": "lookahead 1.0 s",
                "case_key": "a",
                "survived": True,
                "failure": "",
            },
            {
                "controller": "clqr",
                "variant": "lookahead 1.0 s",
                "case_key": "x",
                "survived": True,
                "failure": "",
            },
            {
                "controller": "copr",
                "variant": "default",
                "case_key": "b",
                "survived": False,
                "failure": "cop",
            },
        ]
    )
    store = FakeStore({"a": pose_frame(Q, COP), "b": pose_frame(-Q, COP)})
    ft = np.arange(4) * 0.1
    panels = A.study_panels(st, table, store, ft, {"clqr": "CLQR"}, "{label}, {outcome}")
    assert [p.title for p in panels] == ["CLQR, recovered", "copr, failed: cop"]
    assert [p.bodies[0].color for p in panels] == [A.LIGHT_GREEN, A.DARK_BLUE]
    for k in range(4):  # 1e-12: sin and cos of the same angles, rounding only
        np.testing.assert_allclose(panels[0].bodies[0].joints[k], hand_joints(Q[k]), atol=1e-12)
        np.testing.assert_allclose(panels[1].bodies[0].joints[k], hand_joints(-Q[k]), atol=1e-12)
    path = A.fig7(st, table, store, tmp_path / "fig7.gif", fps=10, speed=1.0, t_end=0.3)
    assert Image.open(path).n_frames == 4


def test_a_study_without_stored_trajectories_is_a_clear_error(tmp_path, no_simulation):
    from lab.engine import study as S

    st = S.load("paper-fig9")
    table = pd.DataFrame(
        [
            {
                "controller": "copr",
                "variant": "default",
                "case_key": "",
                "survived": True,
                "failure": "",
            }
        ]
    )
    with pytest.raises(ValueError, match=r"trajectories = true"):
        A.animate_study(st, table, FakeStore({}), tmp_path / "x.gif")


def test_tracking_panel_draws_the_recorded_model_joints(no_simulation):
    """The model's stick is its recorded joints (ankle, hip, head); the robot's is
    its angles through the biped's own joint function."""
    biped = lab.planar_biped()
    q = np.array([[0.3, -0.6, 0.3], [0.25, -0.62, 0.4]])
    hip = np.array([[0.01, 0.9], [0.02, 0.91]])
    head = np.array([[0.03, 1.6], [0.05, 1.61]])
    frame = pose_frame(
        q,
        np.array([0.01, 0.12]),
        model_hip_x_m=hip[:, 0],
        model_hip_z_m=hip[:, 1],
        model_head_x_m=head[:, 0],
        model_head_z_m=head[:, 1],
        model_cop_m=np.array([0.0, 0.0999]),
    )
    panel = A.tracking_panel(frame, biped, np.array([0.0, 0.1]), "t")
    model, robot = panel.bodies
    for k in range(2):
        np.testing.assert_array_equal(
            model.joints[k], [[0, hip[k, 0], head[k, 0]], [0, hip[k, 1], head[k, 1]]]
        )
        np.testing.assert_allclose(robot.joints[k], biped.joints(q[k]), atol=0)  # same function
    assert A.on_edge(model.cop).tolist() == [False, True]
    assert A.on_edge(robot.cop).tolist() == [False, True]


def test_cli_parses():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    cli_animate.add_cli(sub)
    args = parser.parse_args(["animate", "fig15", "--fps", "10", "--t-end", "1"])
    assert (args.target, args.fps, args.t_end) == ("fig15", 10.0, 1.0)
    assert args.results == "results"  # the store `balance-lab run` writes
    assert args.func is cli_animate._cli


@pytest.mark.parametrize("name, value", [("fps", 0.0), ("speed", -1.0), ("t_end", 0.0)])
def test_bad_animation_settings_are_refused(name, value, tmp_path):
    kw = {"fps": 20.0, "speed": 0.5, "t_end": 3.0, name: value}
    with pytest.raises(ValueError, match=rf"{name} = {value!r} is not allowed: it must be > 0"):
        cli_animate.animate("fig8", tmp_path, results=tmp_path / "r", **kw)


def test_a_moving_foot_is_drawn_where_the_engine_put_it(dip):
    """A MuJoCo frame's foot columns: the sole's corners sit where the engine's own
    contact test puts them (z = lift - x sin(pitch) - h cos(pitch), the formula of
    lab.sim.engines.mujoco_verdict), the box keeps its size, and the chain is drawn
    turned by the foot's pitch and standing on the moved ankle."""
    pitch, slip, lift, h = np.array([0.0, 0.3]), np.array([0.0, 0.02]), np.array([0.0, 0.01]), 0.02
    out = A.foot_outline(pitch, slip, lift, (-0.1, 0.1), h)
    # abs=1e-12 below: a rotation and a shift of numbers of order 0.1, round-off only
    for k in range(2):
        for corner, xc in ((0, -0.1), (1, 0.1)):  # heel, toe of the sole
            z = lift[k] - xc * math.sin(pitch[k]) - h * math.cos(pitch[k])
            assert out[k, 1, corner] == pytest.approx(z, abs=1e-12)
        edges = np.hypot(*np.diff(out[k], axis=1))
        assert edges == pytest.approx([0.2, h, 0.2, h], abs=1e-12)
    frame = pd.DataFrame({"t_s": [0.0, 1.0], "q0_rad": [0.0, 0.1], "q1_rad": [0.0, 0.2],
                          "cop_m": [0.0, 0.0], "foot_pitch_rad": pitch, "foot_slip_m": slip,
                          "foot_lift_m": lift})  # fmt: skip
    b = A.frame_body(dip, frame, "C0", "lqr", np.array([0.0, 1.0]), ankle_height_m=h)
    want = hand_joints(np.array([0.1 + 0.3, 0.2])) + np.array([[0.02], [0.01]])
    assert b.joints[1] == pytest.approx(want, abs=1e-12)
    assert b.foot[1] == pytest.approx(out[1], abs=1e-12)
