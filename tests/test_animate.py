"""lab.reports.animate: stick figures, the foot, the CoP dot that turns red on an edge.

Oracles: hand-computed joint positions of a double pendulum, and the pixels of the
written GIF (red appears exactly in the frames whose CoP is on an edge).
"""

import argparse
import math

import numpy as np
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
    assert A.fig7(tmp_path / "fig7.gif") is None
    assert "clqr" in capsys.readouterr().out
    assert not (tmp_path / "fig7.gif").exists()


def test_cli_parses():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    cli_animate.add_cli(sub)
    args = parser.parse_args(["animate", "fig15", "--fps", "10", "--t-end", "1"])
    assert (args.target, args.fps, args.t_end) == ("fig15", 10.0, 1.0)
    assert args.func is cli_animate._cli
