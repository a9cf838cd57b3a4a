"""Stick-figure animations as GIF, the way the paper's Figs. 7, 8 and 15 show them
(matplotlib with its Pillow writer; no external encoder).

* ``fig7``: the constrained LQR (``clqr``, light green) and the CoP regulator
  (``copr``, dark blue) side by side on the same 17 N s impulse, Fig. 4's model.
* ``fig8``: the CoP regulator's response to a 23 N s impulse.
* ``fig15``: the 3-link robot (black) and the double pendulum it tracks (green),
  100 N for 0.1 s, both CoPs marked (study ``paper-fig15``); ``fig13-14`` is the same
  at 17 N s.
* any declared grid study (``studies/<name>.toml``): one panel per controller, at its
  first disturbance.

Every panel draws the foot and its CoP limits; each body's CoP is a dot on the
foot, in the body's colour, red where the CoP sits on an edge (within
:data:`EDGE_TOL_M`) or beyond it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FOOT_M = (-0.1, 0.1)  # [m] the paper's CoP interval (Section III)
# [m] "on the edge": the lab's failure slack (FailureCriteria.cop_tol_m).  A regulator
# that clamps its CoP at the edge sits within it (the CoP regulator's first-order CoP
# lag overshoots the clamp by < 1 mm), so the dot turns red exactly when it is held
# at, or pushed past, the edge.
EDGE_TOL_M = 1e-3
EDGE_COLOR = "red"
LIGHT_GREEN, DARK_BLUE = "#7fcf7f", "#1f3b7a"
MODEL_GREEN, ROBOT_BLACK = "#2ca02c", "black"
FIGURES = ("fig7", "fig8", "fig13-14", "fig15")
ALIASES = {"paper-fig7": "fig7", "paper-fig8": "fig8", "paper-fig15": "fig15",
           "paper-fig13-14": "fig13-14"}  # fmt: skip
OUT_DIR = Path("results") / "animations"


@dataclass(frozen=True)
class Body:
    """One stick figure over time: ``joints`` (frames, 2, n+1) [m] from the ankle up,
    ``cop`` (frames,) [m], drawn in ``color`` with ``label``."""

    joints: np.ndarray
    cop: np.ndarray
    color: str
    label: str
    lw: float = 3.0


@dataclass(frozen=True)
class Panel:
    """Bodies drawn in the same axes, over one foot."""

    bodies: tuple[Body, ...]
    title: str = ""
    foot_m: tuple[float, float] = FOOT_M


def on_edge(cop, foot_m=FOOT_M, tol: float = EDGE_TOL_M):
    """True where the CoP is within ``tol`` of an edge of the foot, or beyond it."""
    lo, hi = foot_m
    cop = np.asarray(cop, float)
    return (cop <= lo + tol) | (cop >= hi - tol)


def cop_color(cop: float, base: str, foot_m=FOOT_M) -> str:
    return EDGE_COLOR if bool(on_edge(cop, foot_m)) else base


def body(model, t, q, cop, color, label, frame_t, lw=3.0) -> Body:
    """A :class:`Body` sampled at the times ``frame_t`` from arrays at ``t``."""
    idx = np.searchsorted(t, frame_t - 1e-9).clip(0, len(t) - 1)
    joints = np.stack([model.joints(q[k]) for k in idx])
    return Body(joints=joints, cop=np.asarray(cop)[idx], color=color, label=label, lw=lw)


def frame_times(t_end: float, fps: float, speed: float) -> np.ndarray:
    """Simulated times shown by the frames: ``fps`` frames per second of GIF, the
    motion slowed down by ``1 / speed``."""
    return np.arange(0.0, t_end + 1e-9, speed / fps)


class Animator:
    """The figure and its artists; :meth:`update` draws frame ``k``."""

    def __init__(self, panels, frame_t, title: str = ""):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.panels, self.frame_t = tuple(panels), np.asarray(frame_t)
        n = len(self.panels)
        self.fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.8), squeeze=False)
        self.axes = axes[0]
        self.lines, self.dots = [], []
        for ax, panel in zip(self.axes, self.panels):
            self._setup_axes(ax, panel)
            lines, dots = [], []
            for b in panel.bodies:
                (ln,) = ax.plot([], [], "-o", color=b.color, lw=b.lw, ms=3, label=b.label)
                (dot,) = ax.plot([], [], "o", color=b.color, ms=7, zorder=5)
                lines.append(ln)
                dots.append(dot)
            ax.legend(loc="upper left", fontsize=7, frameon=False)
            self.lines.append(lines)
            self.dots.append(dots)
        self.clock = self.fig.text(0.99, 0.01, "", ha="right", va="bottom", fontsize=8)
        if title:
            self.fig.suptitle(title, fontsize=9)
        self.fig.tight_layout()

    @staticmethod
    def _setup_axes(ax, panel: Panel) -> None:
        lo, hi = panel.foot_m
        height = max(float(np.nanmax(b.joints[:, 1, :])) for b in panel.bodies)
        reach = max(float(np.nanmax(np.abs(b.joints[:, 0, :]))) for b in panel.bodies)
        half = max(0.6 * height, reach + 0.1, 2 * max(-lo, hi))
        ax.set_xlim(-half, half)
        ax.set_ylim(-0.12 * height, 1.1 * height)
        ax.set_aspect("equal")
        ax.axhline(-0.02, color="0.8", lw=0.8)  # the ground
        ax.plot([lo, hi], [-0.01, -0.01], color="0.35", lw=5, solid_capstyle="butt")  # foot
        for edge in (lo, hi):  # the CoP limits
            ax.plot([edge, edge], [-0.05, 0.03], color="0.35", lw=1)
        ax.set_title(panel.title, fontsize=9)
        ax.tick_params(labelsize=7)

    @staticmethod
    def dot_z(j: int) -> float:
        """[m] height of body ``j``'s CoP dot: on the foot, then stacked below it so
        that two CoPs in one panel (Fig. 15) stay visible."""
        return -0.01 - 0.045 * j

    def update(self, k: int):
        artists = []
        for panel, lines, dots in zip(self.panels, self.lines, self.dots):
            for j, (b, ln, dot) in enumerate(zip(panel.bodies, lines, dots)):
                ln.set_data(b.joints[k, 0], b.joints[k, 1])
                dot.set_data([b.cop[k]], [self.dot_z(j)])
                dot.set_color(cop_color(b.cop[k], b.color, panel.foot_m))
                artists += [ln, dot]
        self.clock.set_text(f"t = {self.frame_t[k]:.2f} s")
        return artists + [self.clock]

    def save(self, path, fps: float) -> Path:
        from matplotlib.animation import FuncAnimation, PillowWriter

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        anim = FuncAnimation(self.fig, self.update, frames=len(self.frame_t), blit=False)
        anim.save(path, writer=PillowWriter(fps=fps), dpi=80)
        return path

    def close(self) -> None:
        import matplotlib.pyplot as plt

        plt.close(self.fig)


def write_gif(panels, frame_t, path, fps: float = 20.0, title: str = "") -> Path:
    """Render ``panels`` at ``frame_t`` into the GIF ``path``."""
    anim = Animator(panels, frame_t, title)
    try:
        return anim.save(path, fps)
    finally:
        anim.close()


# --- the paper's figures --------------------------------------------------------------


def _trajectory_body(model, tr, color, label, frame_t, lw=3.0) -> Body:
    return body(model, tr.t, tr.q, tr.cop, color, label, frame_t, lw)


def fig7(path, fps=20.0, speed=0.5, t_end=3.0) -> Path | None:
    """Fig. 7: clqr (light green) and copr (dark blue), 17 N s, side by side.  Returns
    None, with a message, when ``clqr`` is not registered."""
    import controllers
    from lab.core.disturbances import Impulse
    from lab.core.models import double_pendulum
    from lab.sim.simulate import simulate

    if "clqr" not in controllers.available():
        print("animate fig7: controller 'clqr' is not registered; Fig. 7 skipped")
        return None
    model = double_pendulum()
    ft = frame_times(t_end, fps, speed)
    panels = []
    for name, color, label in (("clqr", LIGHT_GREEN, "CLQR"), ("copr", DARK_BLUE, "CoPR")):
        tr = simulate(model, controllers.make(name, model), Impulse(17.0), t_final=t_end)
        outcome = "recovered" if tr.recovered else f"failed: {tr.failure}"
        panels.append(
            Panel((_trajectory_body(model, tr, color, label, ft),), f"{label}, {outcome}")
        )
    return write_gif(panels, ft, path, fps, "Fig. 7: 17 N s impulse at the torso's middle")


def fig8(path, fps=20.0, speed=0.5, t_end=3.0) -> Path:
    """Fig. 8: the CoP regulator, 23 N s."""
    import controllers
    from lab.core.disturbances import Impulse
    from lab.core.models import double_pendulum
    from lab.sim.simulate import simulate

    model = double_pendulum()
    ft = frame_times(t_end, fps, speed)
    tr = simulate(model, controllers.make("copr", model), Impulse(23.0), t_final=t_end)
    panel = Panel((_trajectory_body(model, tr, DARK_BLUE, "CoPR", ft),), "CoPR, 23 N s")
    return write_gif([panel], ft, path, fps, "Fig. 8: 23 N s impulse at the torso's middle")


def tracking_panel(result: dict, frame_t) -> Panel:
    """Robot (black) and model (green) of a :mod:`studies.model_tracking` result,
    with both CoPs.  The CoP limits drawn are the robot's real foot."""
    tr, ctrl = result["trajectory"], result["controller"]
    info = tr.info
    qm = np.stack([info["model_q0_rad"], info["model_q1_rad"]], axis=1)
    model_body = body(
        ctrl.tracked, tr.t, qm, info["model_cop_m"], MODEL_GREEN, "model", frame_t, 5.0
    )
    robot_body = _trajectory_body(ctrl.model, tr, ROBOT_BLACK, "robot", frame_t, 2.0)
    return Panel((model_body, robot_body), result["title"])


def fig15(path, fps=20.0, speed=0.5, t_end=3.0, study="paper-fig15") -> Path:
    """Fig. 15: model and robot, 100 N for 0.1 s (or ``study="paper-fig13-14"``)."""
    from studies import model_tracking

    result = model_tracking.run(study, t_final=t_end)
    ft = frame_times(t_end, fps, speed)
    return write_gif(
        [tracking_panel(result, ft)], ft, path, fps, "green: model CoP, black: robot CoP"
    )


def animate_study(name_or_path, path, fps=20.0, speed=0.5, t_end=None) -> Path:
    """A declared grid study: one panel per controller at its first disturbance."""
    import controllers
    from lab.core.models import build_model
    from lab.engine import study as S
    from lab.sim.simulate import simulate

    st = S.load(name_or_path)
    if st.kind != "grid":
        raise ValueError(
            f"study {st.name!r} is a search study; animate needs a grid study (fixed pushes)"
        )
    from lab.core.disturbances import Impulse, Push

    d = st.disturbance
    if d.kind == "impulse":
        dist = Impulse(d.impulse_Ns[0], link=d.link, at=d.at_frac, t=d.t_s)
    else:
        dist = Push(d.force_N[0], d.duration_s[0], link=d.link, at=d.at_frac, t=d.t_s)
    model = build_model(S._model_params(st.model))
    t_final = st.simulation.t_final_s if t_end is None else t_end
    ft = frame_times(t_final, fps, speed)
    colors = (DARK_BLUE, LIGHT_GREEN, "C1", "C3", "C4", "C5")
    panels = []
    for c, color in zip(st.controllers, colors * 4):
        ctrl = controllers.make(c.name, model, **S.resolved_controller_params(st, c))
        tr = simulate(
            model, ctrl, dist, t_final=t_final, dt=st.simulation.dt_s, criteria=st.criteria
        )
        outcome = "recovered" if tr.recovered else f"failed: {tr.failure}"
        label = c.name if c.variant == "default" else f"{c.name} ({c.variant})"
        panels.append(
            Panel((_trajectory_body(model, tr, color, label, ft),), outcome, st.criteria.foot_m)
        )
    return write_gif(panels, ft, path, fps, st.title)


def animate(target: str, out_dir=OUT_DIR, fps=20.0, speed=0.5, t_end=3.0) -> Path | None:
    """``target``: one of :data:`FIGURES` (or ``paper-fig7`` ...) or a study name/path."""
    key = ALIASES.get(target, target)
    path = Path(out_dir) / f"{Path(key).stem}.gif"
    if key == "fig7":
        return fig7(path, fps, speed, t_end)
    if key == "fig8":
        return fig8(path, fps, speed, t_end)
    if key in ("fig15", "fig13-14"):
        study = "paper-fig15" if key == "fig15" else "paper-fig13-14"
        return fig15(path, fps, speed, t_end, study=study)
    return animate_study(target, path, fps, speed, t_end)
