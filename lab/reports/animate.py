"""Stick-figure animations as GIF, the way the paper's Figs. 7, 8 and 15 show them
(matplotlib with its Pillow writer; no external encoder), drawn from the trajectories
a study's cases stored (:meth:`lab.engine.store.Store.trajectory`).  Nothing here
simulates: ``balance-lab animate`` (:mod:`lab.cli.animate`) runs the study behind a
figure through the engine, which resumes from the store, and hands its table and
store to :func:`render`.

* ``fig7`` (study ``paper-fig9``): the constrained LQR (``clqr``, light green) and the
  CoP regulator (``copr``, dark blue) side by side on the same 17 N s impulse, Fig. 4's
  model.
* ``fig8`` (study ``paper-fig5``): the CoP regulator's response to a 23 N s impulse.
* ``fig15`` (study ``paper-fig15``): the 3-link robot (black) and the double pendulum
  it tracks (green), 100 N for 0.1 s, both CoPs marked; ``fig13-14`` (study
  ``paper-fig13-14``) is the same at 17 N s.
* any declared grid study that keeps its trajectories: one panel per controller, at
  its first disturbance.

Every panel draws the foot and its CoP limits; each body's CoP is a dot on the
foot, in the body's colour, red where the CoP sits on an edge (within
:data:`EDGE_TOL_M`) or beyond it.  A trajectory of the MuJoCo engine, whose foot is a
body, draws the foot where it was (its recorded ``foot_pitch_rad``, ``foot_slip_m``,
``foot_lift_m``: :func:`foot_outline`) and the chain standing on it: rolling onto its
toe, sliding, lifting.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lab.core.contact import Contact
from lab.reports import atomic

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
# the study whose stored trajectories each figure draws
FIGURE_STUDIES = {"fig7": "paper-fig9", "fig8": "paper-fig5", "fig13-14": "paper-fig13-14",
                  "fig15": "paper-fig15"}  # fmt: skip
# a controller's colour in every panel (Fig. 7's), the others in turn
CONTROLLER_COLORS = {"clqr": LIGHT_GREEN, "copr": DARK_BLUE}
OTHER_COLORS = ("C1", "C3", "C4", "C5", "C6", "C8")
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
    foot: np.ndarray | None = None  # (frames, 2, 5) the sole's outline, when it moves


def foot_outline(pitch, slip, lift, foot_m, ankle_height_m: float) -> np.ndarray:
    """(n, 2, 5) the closed outline of a box foot spanning ``foot_m`` (heel, toe) about
    the ankle and ``ankle_height_m`` deep, its ankle at ``(slip, lift)`` and the box
    turned by ``pitch`` about the ankle (the lab's sign: positive moves its top toward
    +x, so a point ``(x, z)`` of the foot goes to ``(x cos p + z sin p, -x sin p + z cos p)``)."""
    heel, toe = foot_m
    h = ankle_height_m
    cx = np.array([heel, toe, toe, heel, heel])
    cz = np.array([-h, -h, 0.0, 0.0, -h])
    p = np.asarray(pitch, float)[:, None]
    c, s = np.cos(p), np.sin(p)
    x = cx * c + cz * s + np.asarray(slip, float)[:, None]
    z = -cx * s + cz * c + np.asarray(lift, float)[:, None]
    return np.stack([x, z], axis=1)


@dataclass(frozen=True)
class Panel:
    """Bodies drawn in the same axes, over one foot."""

    bodies: tuple[Body, ...]
    title: str = ""
    foot_m: tuple[float, float] = FOOT_M
    view: tuple[float, float, float, float] | None = None  # (x0, x1, z0, z1) [m]: a zoom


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
        self.lines, self.dots, self.feet = [], [], []
        for ax, panel in zip(self.axes, self.panels):
            self._setup_axes(ax, panel)
            lines, dots = [], []
            for b in panel.bodies:
                (ln,) = ax.plot([], [], "-o", color=b.color, lw=b.lw, ms=3, label=b.label)
                (dot,) = ax.plot([], [], "o", color=b.color, ms=7, zorder=5)
                lines.append(ln)
                dots.append(dot)
                if b.foot is not None:
                    (ft,) = ax.fill(b.foot[0, 0], b.foot[0, 1], color="0.35", zorder=3)
                    self.feet.append((b, ft))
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
        ax.set_xlim(*(panel.view[:2] if panel.view else (-half, half)))
        ax.set_ylim(*(panel.view[2:] if panel.view else (-0.12 * height, 1.1 * height)))
        ax.set_aspect("equal")
        moving = [b.foot for b in panel.bodies if b.foot is not None]
        ground = float(np.nanmin(moving[0][0, 1])) if moving else -0.02
        ax.axhline(ground, color="0.8", lw=0.8)  # the ground
        if not moving:  # the paper's foot, pinned: a bar; a moving foot is drawn per frame
            ax.plot([lo, hi], [-0.01, -0.01], color="0.35", lw=5, solid_capstyle="butt")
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
        for b, ft in self.feet:
            ft.set_xy(b.foot[k].T)
            artists.append(ft)
        self.clock.set_text(f"t = {self.frame_t[k]:.2f} s")
        return artists + [self.clock]

    def save(self, path, fps: float) -> Path:
        from matplotlib.animation import FuncAnimation, PillowWriter

        path = Path(path)
        anim = FuncAnimation(self.fig, self.update, frames=len(self.frame_t), blit=False)
        with atomic.replacing(path) as tmp:
            anim.save(tmp, writer=PillowWriter(fps=fps), dpi=80)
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


# --- from stored trajectories --------------------------------------------------------


def figure_key(target: str) -> str | None:
    """``"fig7"`` for ``fig7`` or ``paper-fig7`` ...; None for a study."""
    key = ALIASES.get(target, target)
    return key if key in FIGURES else None


def study_of(target: str) -> str:
    """The study whose trajectories ``target`` draws (a figure's, or ``target``)."""
    key = figure_key(target)
    return FIGURE_STUDIES[key] if key else target


def frame_body(
    model, frame, color, label, frame_t, lw=3.0, foot_m=FOOT_M, ankle_height_m=None
) -> Body:
    """A :class:`Body` of ``model`` from a stored trajectory frame (``t_s``,
    ``q<i>_rad``, ``cop_m``; a MuJoCo trial's ``foot_*`` columns move the foot, whose
    ``q0`` is measured from the foot: the chain is drawn turned by the foot's pitch and
    standing on its ankle)."""
    t = frame["t_s"].to_numpy()
    q = np.stack([frame[f"q{i}_rad"].to_numpy() for i in range(model.nq)], axis=1)
    cop = frame["cop_m"].to_numpy()
    if "foot_pitch_rad" not in frame:
        return body(model, t, q, cop, color, label, frame_t, lw)
    idx = np.searchsorted(t, frame_t - 1e-9).clip(0, len(t) - 1)
    pose = [np.nan_to_num(frame[c].to_numpy()[idx]) for c in ("foot_pitch_rad", "foot_slip_m")]
    lift = frame["foot_lift_m"].to_numpy()[idx] if "foot_lift_m" in frame else 0 * pose[0]
    pitch, slip, lift = pose[0], pose[1], np.nan_to_num(lift)
    qa = q[idx].copy()
    qa[:, 0] += pitch
    joints = np.stack([model.joints(qk) for qk in qa]) + np.stack([slip, lift], axis=1)[:, :, None]
    h = Contact().ankle_height_m if ankle_height_m is None else ankle_height_m
    foot = foot_outline(pitch, slip, lift, foot_m, h)
    return Body(joints=joints, cop=cop[idx], color=color, label=label, lw=lw, foot=foot)


def tracking_panel(frame, robot, frame_t, title: str = "") -> Panel:
    """Robot (black) and model (green) of a model-tracking trajectory, with both
    CoPs.  The model is drawn through its recorded joints (ankle, ``model_hip_*``,
    ``model_head_*``), the robot through its angles; the CoP limits drawn are the
    robot's real foot."""
    t = frame["t_s"].to_numpy()
    idx = np.searchsorted(t, frame_t - 1e-9).clip(0, len(t) - 1)
    xs = np.stack([np.zeros(len(t)), frame["model_hip_x_m"], frame["model_head_x_m"]], axis=1)
    zs = np.stack([np.zeros(len(t)), frame["model_hip_z_m"], frame["model_head_z_m"]], axis=1)
    joints = np.stack([xs[idx], zs[idx]], axis=1)
    cop = frame["model_cop_m"].to_numpy()[idx]
    model_body = Body(joints=joints, cop=cop, color=MODEL_GREEN, label="model", lw=5.0)
    robot_body = frame_body(robot, frame, ROBOT_BLACK, "robot", frame_t, 2.0)
    return Panel((model_body, robot_body), title)


def _model_of(study):
    from lab.core.models import make_model

    return make_model(study.model.builder, dict(study.model.params))


def _outcome(row) -> str:
    ok = row.get("survived")
    return "recovered" if ok is True or ok is np.True_ else f"failed: {row.get('failure')}"


def _first_rows(table) -> list:
    """The first row (the study's first disturbance) of each (controller, variant)."""
    seen, rows = set(), []
    for _, row in table.iterrows():
        key = (row["controller"], row["variant"])
        if key not in seen:
            seen.add(key)
            rows.append(row)
    return rows


def study_panels(study, table, store, frame_t, labels=None, titles="{outcome}") -> list[Panel]:
    """One panel per controller of a grid study, from its stored trajectories.
    ``labels``: controller -> label (default: the name, and the variant if not
    default); ``titles``: the panel title, formatted with ``label`` and ``outcome``."""
    model = _model_of(study)
    foot = tuple(dict(study.failure)["foot_m"])
    panels, others = [], iter(OTHER_COLORS * 4)
    for row in _first_rows(table):
        name, variant = row["controller"], row["variant"]
        frame = store.trajectory(row["case_key"]) if row["case_key"] else None
        if frame is None:
            continue
        label = (labels or {}).get(name) or (
            name if variant == "default" else f"{name} ({variant})"
        )
        color = CONTROLLER_COLORS.get(name) or next(others)
        declared = getattr(study, "contact", None)  # the study's [contact], as pairs
        h = Contact(**dict(declared or {})).ankle_height_m
        b = frame_body(model, frame, color, label, frame_t, foot_m=foot, ankle_height_m=h)
        title = titles.format(label=label, outcome=_outcome(row))
        panels.append(Panel((b,), title, foot))
        if b.foot is not None:  # a foot that moves: beside the body, the foot up close
            pitch = float(np.nanmax(np.abs(frame["foot_pitch_rad"].to_numpy())))
            panels.append(Panel((b,), f"its foot (rolls up to {pitch:.3f} rad)", foot,
                                view=foot_view(foot, h)))  # fmt: skip
    return panels


def foot_view(foot_m, ankle_height_m: float) -> tuple[float, float, float, float]:
    """(x0, x1, z0, z1) [m]: the foot and a little of the leg above it, up close."""
    lo, hi = foot_m
    span = hi - lo
    return (lo - 0.25 * span, hi + 0.25 * span, -2 * ankle_height_m, 0.5 * span)


def animate_study(
    study,
    table,
    store,
    path,
    fps=20.0,
    speed=0.5,
    t_end=None,
    title=None,
    labels=None,
    titles="{outcome}",
) -> Path:
    """A grid study's GIF: one panel per controller at its first disturbance, from the
    trajectories in ``store`` (the study must keep them: ``[output] trajectories``)."""
    if study.kind != "grid":
        raise ValueError(
            f"study {study.name!r} is a {study.kind} study; animate needs a grid study "
            "(fixed pushes) or one of the figures " + ", ".join(FIGURES)
        )
    t_final = study.simulation.t_final_s if t_end is None else t_end
    ft = frame_times(t_final, fps, speed)
    panels = study_panels(study, table, store, ft, labels, titles)
    if not panels:
        raise ValueError(
            f"study {study.name!r} has no stored trajectories to animate: it needs "
            "[output] trajectories = true"
        )
    return write_gif(panels, ft, path, fps, study.title if title is None else title)


def fig7(study, table, store, path, fps=20.0, speed=0.5, t_end=3.0) -> Path:
    """Fig. 7: clqr (light green) and copr (dark blue), 17 N s, side by side (study
    ``paper-fig9``)."""
    return animate_study(
        study,
        table,
        store,
        path,
        fps,
        speed,
        t_end,
        "Fig. 7: 17 N s impulse at the torso's middle",
        {"clqr": "CLQR", "copr": "CoPR"},
        "{label}, {outcome}",
    )


def fig8(study, table, store, path, fps=20.0, speed=0.5, t_end=3.0) -> Path:
    """Fig. 8: the CoP regulator, 23 N s (study ``paper-fig5``)."""
    return animate_study(
        study,
        table,
        store,
        path,
        fps,
        speed,
        t_end,
        "Fig. 8: 23 N s impulse at the torso's middle",
        {"copr": "CoPR"},
        "{label}, 23 N s",
    )


def fig15(study, keys, store, path, fps=20.0, speed=0.5, t_end=3.0) -> Path:
    """Fig. 15: model and robot (study ``paper-fig15``; or ``paper-fig13-14``), from
    the Python study's stored trajectory (its case among ``keys``)."""
    keys = list(keys)
    frame = store.trajectory(keys[0]) if keys else None
    if frame is None:
        raise ValueError(f"study {study.name!r} has no stored trajectory to animate")
    ft = frame_times(t_end, fps, speed)
    panel = tracking_panel(frame, _model_of(study), ft, study.title)
    return write_gif([panel], ft, path, fps, "green: model CoP, black: robot CoP")


def render(
    target: str, study, result, store, out_dir=OUT_DIR, fps=20.0, speed=0.5, t_end=3.0
) -> Path:
    """The GIF of ``target`` (one of :data:`FIGURES`, ``paper-fig7`` ..., or a study)
    from ``study``'s result (:class:`lab.engine.table.StudyTable`) and stored
    trajectories, written to ``out_dir``."""
    key = figure_key(target)
    table = result.table
    path = Path(out_dir) / f"{Path(key or target).stem}.gif"
    if key == "fig7":
        return fig7(study, table, store, path, fps, speed, t_end)
    if key == "fig8":
        return fig8(study, table, store, path, fps, speed, t_end)
    if key in ("fig15", "fig13-14") or study.kind == "python":
        return fig15(study, result.case_keys, store, path, fps, speed, t_end)
    return animate_study(study, table, store, path, fps, speed, t_end)
