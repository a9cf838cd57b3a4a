"""The robot's pictures: its trial as a GIF, drawn from its recorded positions
(``q = qpos``), and the ``humanoid-fig6`` table as Fig. 6's bars (:func:`fig6_bars`).

:func:`render` poses the robot at each frame's record (``mj_kinematics``: no
simulation) and draws it with MuJoCo's offscreen renderer through an EGL context
(:func:`frames_mujoco`; this machine has EGL, not OSMesa), the links' collision boxes
seen from the side, the push marked by a red arrow while it acts.  Where no OpenGL
context can be made, :func:`frames_sagittal` draws the links' sagittal projection
(body origins joined to their parents) with matplotlib instead.  The GIF is written
atomically with Pillow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lab.reports import atomic

WIDTH, HEIGHT = 480, 360  # [px] each frame
FPS = 25  # frames per second of the GIF (real time: one frame per 40 ms of trial)


def _frame_records(t, fps: int, speed: float) -> np.ndarray:
    """The record index of each frame: one frame every ``speed / fps`` seconds."""
    step = speed / fps
    want = np.arange(t[0], t[-1] + 1e-12, step)
    idx = np.searchsorted(t, want)
    return np.unique(np.clip(idx, 0, len(t) - 1))


def _per_frame(values, idx) -> np.ndarray:
    """Per frame, the value of largest magnitude among the records since the frame
    before (so a 10 ms pulse between two frames 20 ms apart still shows)."""
    out = np.empty(len(idx))
    prev = idx[0] - 1
    for j, b in enumerate(idx):
        seg = values[prev + 1 : b + 1]
        out[j] = seg[np.argmax(np.abs(seg))]
        prev = b
    return out


def frames_mujoco(robot, q, push=None, width=WIDTH, height=HEIGHT, t=None) -> list[np.ndarray]:
    """(height, width, 3) images of ``robot`` at each row of ``q``, seen from its left by
    a camera fixed where the robot started; ``push[i]`` [N] (or None) draws the force on
    the torso at frame ``i``, ``t[i]`` [s] (or None) the time in a corner."""
    import mujoco
    from mujoco.egl import GLContext

    m = robot.mj_shapes
    ctx = GLContext(width, height)
    ctx.make_current()
    try:
        d = mujoco.MjData(m)
        scene = mujoco.MjvScene(m, maxgeom=1000)
        cam = mujoco.MjvCamera()
        opt = mujoco.MjvOption()
        con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        cam.distance, cam.azimuth, cam.elevation = 2.8, 90.0, -10.0  # from the robot's left
        cam.lookat[:] = [q[0][0], q[0][1], 0.75]
        view = mujoco.MjrRect(0, 0, width, height)
        torso = robot.check_link(-1)
        out = []
        for i, row in enumerate(q):
            d.qpos[:] = row
            mujoco.mj_kinematics(m, d)
            mujoco.mjv_updateScene(m, d, opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
            if push is not None and push[i] and scene.ngeom < scene.maxgeom:
                tip = d.xipos[torso]
                tail = tip - np.array([0.3 * np.sign(push[i]), 0.0, 0.0])
                g = scene.geoms[scene.ngeom]
                mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3),
                                    np.zeros(9), np.array([1, 0, 0, 1], dtype=np.float32))
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, 0.02, tail, tip)
                scene.ngeom += 1
            mujoco.mjr_render(view, scene, con)
            if t is not None:
                label = f"t = {t[i]:.2f} s" + (f"   push {push[i]:.0f} N" if push is not None
                                                 and push[i] else "")
                mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT,
                                   view, label, "", con)
            px = np.empty((height, width, 3), dtype=np.uint8)
            mujoco.mjr_readPixels(px, None, view, con)
            out.append(np.flipud(px).copy())
        con.free()
    finally:
        ctx.free()
    return out


def frames_sagittal(robot, q, push=None, width=WIDTH, height=HEIGHT) -> list[np.ndarray]:
    """The same frames drawn with matplotlib: every body's origin joined to its
    parent's, projected on the sagittal (x, z) plane, the soles as bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco

    m = robot.mj
    d = mujoco.MjData(m)
    fig, ax = plt.subplots(figsize=(width / 100, height / 100), dpi=100)
    out = []
    for i, row in enumerate(q):
        d.qpos[:] = row
        mujoco.mj_kinematics(m, d)
        ax.clear()
        for b in range(2, m.nbody):
            p, c = d.xpos[m.body_parentid[b]], d.xpos[b]
            ax.plot([p[0], c[0]], [p[2], c[2]], color="0.2", lw=2)
        for g in robot.sole_geoms():
            x, sx = d.geom_xpos[g][0], m.geom_size[g][0]
            ax.plot([x - sx, x + sx], [0, 0], color="k", lw=4)
        if push is not None and push[i]:
            tip = d.xipos[robot.check_link(-1)]
            ax.annotate("", xy=(tip[0], tip[2]), xytext=(tip[0] - 0.3 * np.sign(push[i]), tip[2]),
                        arrowprops=dict(color="red", width=2))
        ax.set_xlim(row[0] - 0.8, row[0] + 0.8)
        ax.set_ylim(-0.05, 1.9)
        ax.set_aspect("equal")
        ax.axhline(0, color="0.5", lw=1)
        fig.canvas.draw()
        out.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return out


def render(robot, traj, path, push_N=None, fps: int = FPS, speed: float = 1.0) -> dict:
    """Write ``traj`` (a robot :class:`~lab.sim.simulate.Trajectory`, or anything with
    its ``t`` and ``q``) as a GIF at ``path``; ``push_N`` (per record; by default
    ``traj.info["push_x_N"]`` where there is one) marks the push.  ``speed`` < 1 is slow
    motion.  Returns ``{"path", "frames", "renderer"}``; ``renderer`` says which drew it
    (``"mujoco-egl"`` or ``"matplotlib"``)."""
    from PIL import Image

    if speed <= 0 or fps <= 0:
        raise ValueError(f"speed = {speed!r}, fps = {fps!r} are not allowed: both must be > 0")
    if push_N is None:
        push_N = getattr(traj, "info", {}).get("push_x_N")
    idx = _frame_records(traj.t, fps, speed)
    idx = idx[np.isfinite(traj.q[idx]).all(axis=1)]  # records after an early stop: none
    q = traj.q[idx]
    push = None if push_N is None else _per_frame(np.asarray(push_N, dtype=float), idx)
    try:
        images, renderer = frames_mujoco(robot, q, push, t=traj.t[idx]), "mujoco-egl"
    except Exception:  # noqa: BLE001 - no OpenGL context here: draw it with matplotlib
        images, renderer = frames_sagittal(robot, q, push), "matplotlib"
    path = Path(path)
    with atomic.replacing(path) as tmp:
        first, *rest = (Image.fromarray(im) for im in images)
        first.save(tmp, format="GIF", save_all=True, append_images=rest,
                   duration=int(round(1000 / fps)), loop=0)
    return {"path": path, "frames": len(images), "renderer": renderer}


def fig6_bars(table, path) -> Path:
    """Fig. 6 on the robot: per template controller, the largest impulse TALOS survives
    beside the same controller's on the fitted template, forward and backward panels,
    with ``m w d`` and the template's bound as lines.  ``table``: the study's rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dirs = [d for d in ("forward", "backward") if (table["direction"] == d).any()]
    fig, axes = plt.subplots(1, len(dirs), figsize=(5.5 * len(dirs), 4), squeeze=False)
    for ax, direction in zip(axes[0], dirs, strict=True):
        rows = table[table["direction"] == direction]
        x = np.arange(len(rows))
        ax.bar(x - 0.2, rows["max_impulse_Ns"], 0.4, label="TALOS (whole-body QP)")
        ax.bar(x + 0.2, rows["template_max_impulse_Ns"], 0.4, label="fitted template", alpha=0.6)
        ax.axhline(rows["lipm_ankle_bound_Ns"].iloc[0], color="k", ls="--", lw=1, label="m w d")
        if np.isfinite(rows["template_bound_Ns"]).any():
            ax.axhline(rows["template_bound_Ns"].iloc[0], color="C3", ls=":", lw=1,
                       label="template's bound")
        ax.set_xticks(x, rows["controller"], rotation=20)
        ax.set_ylabel("largest impulse survived [N s]")
        ax.set_title(f"{direction} pushes")
    axes[0][0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    out = atomic.savefig(fig, path, dpi=100)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    """``python -m lab.reports.robot_anim IN OUT [--speed S]``: ``IN`` a trajectory the
    ``humanoid-fig6`` study saved (``.npz``: ``t``, ``q``, ``push_x_N``) drawn as the GIF
    ``OUT``, or its ``table.csv`` drawn as Fig. 6's bars (``OUT`` a ``.png``)."""
    import argparse
    from types import SimpleNamespace

    from lab.core.humanoid import talos

    ap = argparse.ArgumentParser(prog="python -m lab.reports.robot_anim", description=main.__doc__)
    ap.add_argument("input", help="largest_push.npz (a GIF) or table.csv (the bars)")
    ap.add_argument("out")
    ap.add_argument("--speed", type=float, default=0.5, help="playback speed (0.5: half)")
    args = ap.parse_args(argv)
    if args.input.endswith(".csv"):
        import pandas as pd

        print(f"wrote {fig6_bars(pd.read_csv(args.input), args.out)}")
        return 0
    try:
        with np.load(args.input) as z:
            traj = SimpleNamespace(t=z["t"], q=z["q"], info={"push_x_N": z["push_x_N"]})
    except (OSError, KeyError, ValueError) as err:
        raise SystemExit(f"trajectory = {args.input!r} is not readable: {err}") from None
    res = render(talos(), traj, args.out, speed=args.speed)
    print(f"wrote {res['path']} ({res['frames']} frames, {res['renderer']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
