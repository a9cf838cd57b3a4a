"""Plots of study tables (matplotlib, Agg backend, PNG): look-alikes of the paper's
Figs. 5, 6 and 9, and a sweep view.

* ``bars`` (Fig. 6): the largest survivable impulse per controller, the paper's
  stated numbers marked beside our bars, "bar chart only" where the paper gives no
  number, and the physical bound as a line when the table has it.
* ``response`` (Fig. 5): angles, torques, CoP and normal force of each trial.
* ``compare`` (Fig. 9): the trials at one impulse overlaid, one colour per controller.
* ``sweep``: peak |CoP| against the impulse, failures marked.
* ``tracking`` (Figs. 13, 14): a model-tracking trial (a Python study) from its
  stored trajectory: operating points, tracking errors, both CoPs, the CMs.
* ``animation`` (Figs. 7, 8, 15): stick-figure GIFs (:mod:`lab.reports.animate`).

Every plot is drawn from the table and the stored trajectories; nothing here
simulates.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from lab.analysis.robustness import lip_push_limit_N, lip_reference, ranking  # noqa: E402
from lab.reports import atomic  # noqa: E402


def save(fig, path) -> Path:
    """Lay out, write (creating the folder; atomically: :mod:`lab.reports.atomic`) and
    close a figure; return its path."""
    path = Path(path)
    try:
        fig.tight_layout()
        atomic.savefig(fig, path, dpi=120)
    finally:
        plt.close(fig)
    return path


def _survived(v) -> bool:
    return isinstance(v, (bool, np.bool_)) and bool(v)


def _label(row) -> str:
    if row["variant"] == "default":
        return row["controller"]
    return f"{row['controller']}\n" + str(row["variant"]).replace(",", "\n")


# the colour of each world of a [[world]] study: (engine, criterion) -> colour
WORLD_COLORS = {("lab", "rule"): "#4c72b0", ("mujoco", "rule"): "#dd8452",
                ("mujoco", "physics"): "#55a868"}  # fmt: skip


def plot_world_bars(table: pd.DataFrame, path: Path, title: str = "") -> Path:
    """Fig. 6 in several worlds: per controller one bar per (engine, criterion), the
    MuJoCo-physics bar hatched where its trials recovered on a rolled foot (its
    ``first_foot_roll_Ns`` lies below its ``max_impulse_Ns``)."""
    worlds = list(dict.fromkeys(zip(table["engine"], table["criterion"])))
    base = table["variant"].map(lambda v: str(v).rsplit(", ", 1)[0] if ", " in str(v) else "")
    groups = list(dict.fromkeys(zip(table["controller"], base)))
    width = 0.8 / len(worlds)
    fig, ax = plt.subplots(figsize=(max(5.5, 1.6 * len(groups) + 2), 4.4))
    for j, (engine, criterion) in enumerate(worlds):
        for i, (name, b) in enumerate(groups):
            mask = (table["controller"] == name) & (base == b) & (table["engine"] == engine)
            row = table[mask & (table["criterion"] == criterion)]
            if row.empty:
                continue
            v = float(row["max_impulse_Ns"].iloc[0])
            roll = float(row["first_foot_roll_Ns"].iloc[0]) if "first_foot_roll_Ns" in row else 0.0
            x = i - 0.4 + width * (j + 0.5)
            ax.bar(x, v, width=0.9 * width, color=WORLD_COLORS.get((engine, criterion), f"C{j}"),
                   hatch="//" if 0.0 < roll <= v else None,
                   label=f"{engine}, {criterion}" if i == 0 else None)  # fmt: skip
            if math.isfinite(v):
                ax.text(x, v + 0.3, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(groups)), [n if not b else f"{n}\n{b}" for n, b in groups], fontsize=8)
    ax.set_ylabel("largest survivable impulse [N s]")
    ax.set_title(title or "Maximum push in each world", fontsize=10)
    ax.legend(fontsize=8, loc="upper left", title="hatched: recovered on a rolled foot",
              title_fontsize=7)  # fmt: skip
    top = np.nanmax(np.concatenate([table["max_impulse_Ns"].to_numpy(float), [1.0]]))
    ax.set_ylim(0, 1.3 * top)
    return save(fig, path)


def plot_bars(table: pd.DataFrame, path: Path, title: str = "") -> Path:
    """Fig. 6 look-alike (:func:`plot_world_bars` for a study of several worlds)."""
    if "criterion" in table:
        return plot_world_bars(table, path, title)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.5 * len(table) + 2), 4.4))
    x = np.arange(len(table))
    ours = table["max_impulse_Ns"].to_numpy(dtype=float)
    ax.bar(x, ours, width=0.55, color="#4c72b0", label="this lab")
    tallest = max([v for v in ours if math.isfinite(v)] + [1.0])
    for i, v in enumerate(ours):
        # the value inside the bar's top, so that a bound line just above stays clear
        if math.isfinite(v) and v > 0.15 * tallest:
            ax.text(
                i, v - 0.01 * tallest, f"{v:.1f}", ha="center", va="top", fontsize=8, color="white"
            )
        elif math.isfinite(v):
            ax.text(i, v + 0.01 * tallest, f"{v:.1f}", ha="center", va="bottom", fontsize=8)
    paper = table["paper_max_impulse_Ns"].to_numpy(dtype=float)
    have = np.isfinite(paper)
    if have.any():
        ax.scatter(
            x[have] + 0.33,
            paper[have],
            marker="D",
            color="#c44e52",
            zorder=3,
            label="paper (stated in text)",
        )
        for i in np.flatnonzero(have):
            ax.text(i + 0.42, paper[i], f"{paper[i]:g}", color="#c44e52", va="center", fontsize=8)
    inside = {"bar chart": "paper: bar\nchart only", "not in the paper": "beyond\nthe paper"}
    for i, note in enumerate(table["paper_note"]):
        text = next((t for key, t in inside.items() if key in str(note)), None)
        if not have[i] and text:
            ax.text(
                i,
                0.5,
                text,
                ha="center",
                va="bottom",
                fontsize=7,
                color="white",
            )
    bound = table["bound_Ns"].dropna().unique() if "bound_Ns" in table else []
    for b in bound:
        ax.axhline(b, color="k", ls="--", lw=1, label=f"physical bound {b:.1f} N s")
    ax.set_xticks(x, [_label(r) for _, r in table.iterrows()], fontsize=7)
    ax.set_ylabel("largest survivable impulse [N s]")
    ax.set_title(title or "Maximum push before foot rotation / falling", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    top = np.nanmax(np.concatenate([ours, paper, np.asarray(bound, dtype=float), [1.0]]))
    ax.set_ylim(0, 1.3 * top)  # room for the legend above the bars and the bound
    return save(fig, path)


def _series(frame: pd.DataFrame, prefix: str, suffix: str) -> list[str]:
    """Columns ``<prefix><joint index><suffix>`` (``q0_rad``, ``tau1_Nm``), by joint;
    info columns such as ``tau_d0_Nm`` do not match."""
    pat = re.compile(rf"^{re.escape(prefix)}(\d+){re.escape(suffix)}$")
    found = [(int(m.group(1)), c) for c in frame.columns if (m := pat.match(c))]
    return [c for _, c in sorted(found)]


def push_label(row) -> str:
    """ "23 N s impulse" or "205 N for 0.1 s" for a table row."""
    if row.get("disturbance") == "push":
        return f"{row['force_N']:g} N for {row['duration_s']:g} s"
    return f"{row['impulse_Ns']:g} N s impulse"


def _joint_name(i: int, n: int) -> str:
    return {0: "ankle", 1: "hip" if n == 2 else "knee", 2: "hip"}.get(i, f"joint {i}")


def plot_response(frame: pd.DataFrame, path: Path, title: str, foot=(-0.1, 0.1)) -> Path:
    """Fig. 5 look-alike: angles, torques, CoP, normal force of one trial."""
    t = frame["t_s"]
    fig, axes = plt.subplots(4, 1, figsize=(6.0, 7.5), sharex=True)
    qs = _series(frame, "q", "_rad")
    for i, c in enumerate(qs):
        axes[0].plot(t, frame[c], label=_joint_name(i, len(qs)))
    axes[0].set_ylabel("angle [rad]")
    for i, c in enumerate(_series(frame, "tau", "_Nm")):
        axes[1].plot(t, frame[c], label=_joint_name(i, len(qs)))
    axes[1].set_ylabel("torque [N m]")
    axes[2].plot(t, frame["cop_m"], color="k")
    for f in foot:
        axes[2].axhline(f, color="r", ls="--", lw=0.8)
    axes[2].set_ylabel("CoP [m]")
    axes[3].plot(t, frame["f_normal_N"], color="k")
    axes[3].set_ylabel("normal force [N]")
    axes[3].set_xlabel("time [s]")
    for ax in axes[:2]:
        ax.legend(fontsize=8)
    axes[0].set_title(title, fontsize=10)
    return save(fig, path)


def plot_compare(frames: dict[str, pd.DataFrame], path: Path, title: str, foot=(-0.1, 0.1)):
    """Fig. 9 look-alike: several controllers' responses to one impulse."""
    fig, axes = plt.subplots(3, 2, figsize=(9.0, 7.0), sharex=True)
    for label, frame in frames.items():
        t = frame["t_s"]
        qs = _series(frame, "q", "_rad")
        taus = _series(frame, "tau", "_Nm")
        for j in range(min(2, len(qs))):
            axes[0, j].plot(t, frame[qs[j]], label=label)
            axes[0, j].set_ylabel(f"{_joint_name(j, len(qs))} angle [rad]")
            axes[1, j].plot(t, frame[taus[j]], label=label)
            axes[1, j].set_ylabel(f"{_joint_name(j, len(qs))} torque [N m]")
        axes[2, 0].plot(t, frame["cop_m"], label=label)
        axes[2, 1].plot(t, frame["f_normal_N"], label=label)
    for f in foot:
        axes[2, 0].axhline(f, color="r", ls="--", lw=0.8)
    axes[2, 0].set_ylabel("CoP [m]")
    axes[2, 1].set_ylabel("normal force [N]")
    for ax in axes[2]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return save(fig, path)


def plot_sweep(table: pd.DataFrame, path: Path, title: str, foot=(-0.1, 0.1)) -> Path:
    """Peak |CoP| against impulse per controller; failed trials as crosses."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for (c, v), g in table.groupby(["controller", "variant"], sort=False):
        label = c if v == "default" else f"{c} {v}"
        (line,) = ax.plot(g["impulse_Ns"], g["max_cop_m"], marker=".", label=label)
        bad = g[g["survived"] != True]  # noqa: E712
        ax.plot(bad["impulse_Ns"], bad["max_cop_m"], "x", color=line.get_color())
    ax.axhline(max(abs(foot[0]), abs(foot[1])), color="r", ls="--", lw=0.8, label="foot edge")
    ax.set_xlabel("impulse [N s]")
    ax.set_ylabel("peak |CoP| [m]  (x: failed)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return save(fig, path)


def slug(*parts) -> str:
    """``parts`` joined by ``_`` as a file name: letters, digits and ``-.=`` kept,
    anything else ``_``."""
    text = "_".join(str(p) for p in parts)
    return "".join(ch if ch.isalnum() or ch in "-.=" else "_" for ch in text)


def make_plots(study, result, store, folder: Path) -> tuple[list[Path], list[str]]:
    """The plots ``study.output.plots`` asks for, drawn from ``result`` (a
    :class:`lab.engine.table.StudyTable`) into ``folder``: ``(paths drawn, what could
    not be drawn)``.  A plot that fails is skipped with a warning and named in the
    second list: the table and the store are the results, a plot only shows them."""
    out, failed = [], []
    for kind in study.output.plots:
        try:
            out += _plots_of_kind(kind, study, result, store, Path(folder))
        except Exception as err:  # noqa: BLE001
            msg = f"plot {kind!r} failed: {type(err).__name__}: {err}"
            warnings.warn(msg, stacklevel=2)
            failed.append(msg)
    return out, failed


TRACKING_POINTS = ("hip_x", "hip_z", "head_x", "head_z")  # the operating points, Eq. (11)


def plot_tracking(frame: pd.DataFrame, path: Path, title: str, foot=(-0.1, 0.1)) -> Path:
    """Figs. 13/14 as one PNG: the operating points of model (dashed) and robot (x,
    then z), the tracking errors, the two CoPs against the foot, and the CM (robot,
    model, and the model's desired CM of Eq. 14)."""
    t = frame["t_s"].to_numpy()
    col = {c: frame[c].to_numpy() for c in frame.columns}
    fig, axes = plt.subplots(5, 1, figsize=(7, 11), sharex=True)
    colors = dict(zip(TRACKING_POINTS, ("C0", "C1", "C2", "C3")))
    for ax, axis in zip(axes[:2], ("x", "z")):
        for p in (f"hip_{axis}", f"head_{axis}"):
            ax.plot(t, col[f"robot_{p}_m"], color=colors[p], label=f"robot {p}")
            ax.plot(t, col[f"model_{p}_m"], color=colors[p], ls="--", label=f"model {p}")
        ax.set_ylabel(f"operating point {axis} [m]")
        ax.legend(ncol=2, fontsize=7)
    for p in TRACKING_POINTS:
        axes[2].plot(t, 1e3 * col[f"e_{p}_m"], color=colors[p], label=f"e {p}")
    axes[2].set_ylabel("P_m - P_r [mm]")
    axes[2].legend(ncol=4, fontsize=7)
    ax = axes[3]
    ax.plot(t, col["cop_m"], color="k", label="robot CoP")
    ax.plot(t, col["model_cop_m"], color="g", label="model CoP")
    for edge in foot:
        ax.axhline(edge, color="r", lw=0.8, ls=":")
    ax.set_ylabel("CoP [m]")
    ax.legend(fontsize=8)
    ax = axes[4]
    ax.plot(t, col["com_x_m"], color="k", label="robot CM x")
    ax.plot(t, col["model_com_x_m"], color="g", label="model CM x")
    ax.plot(t, col["model_cm_des_m"], color="g", ls=":", label="model desired CM (Eq. 14)")
    ax.set_ylabel("CM x [m]")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    try:
        return atomic.savefig(fig, path, dpi=100)
    finally:
        plt.close(fig)


def _plots_of_kind(kind, study, result, store, folder) -> list[Path]:
    table = result.table
    foot = dict(study.failure)["foot_m"]
    out = []
    if kind == "tracking":
        for key in result.case_keys:
            frame = store.trajectory(key)
            if frame is not None:
                out.append(plot_tracking(frame, folder / f"{study.name}.png", study.title, foot))
    elif kind == "bars":
        out.append(plot_bars(table, folder / "max_impulse.png", study.title))
    elif kind == "robot_bars":  # humanoid-fig6: the robot beside its template
        from lab.reports.robot_anim import fig6_bars

        out.append(fig6_bars(table, folder / "max_impulse.png"))
    elif kind == "sweep":
        out.append(plot_sweep(table, folder / "sweep.png", study.title, foot))
    elif kind == "response":
        for _, row in table.iterrows():
            frame = store.trajectory(row["case_key"]) if row["case_key"] else None
            if frame is None:
                continue
            name = slug("response", row["controller"], row["variant"], f"{row['impulse_Ns']:g}Ns")
            outcome = "recovered" if _survived(row["survived"]) else f"failed: {row['failure']}"
            title = f"{row['controller']} ({row['variant']}): {push_label(row)}, {outcome}"
            out.append(plot_response(frame, folder / f"{name}.png", title, foot))
    elif kind == "animation":  # stick figures, one panel per controller (lab.reports.animate)
        from lab.reports import animate

        t_end = min(3.0, study.simulation.t_final_s)
        path = animate.animate_study(study, table, store, folder / f"{study.name}.gif", t_end=t_end)
        if path is not None:
            out.append(path)
    elif kind == "push_map":
        out += _push_maps(study, table, folder)
    elif kind == "ranking":
        out.append(plot_ranking(ranking(table), folder / "ranking.png", study.title))
    elif kind == "compare":
        for impulse, g in table.groupby("impulse_Ns", sort=True):
            what = push_label(g.iloc[0])
            frames = {}
            for _, row in g.iterrows():
                frame = store.trajectory(row["case_key"]) if row["case_key"] else None
                if frame is not None:
                    lab = (
                        row["controller"]
                        if row["variant"] == "default"
                        else (f"{row['controller']} {row['variant']}")
                    )
                    frames[lab] = frame
            if frames:
                title = f"{study.title}: {what}"
                out.append(plot_compare(frames, folder / f"compare_{impulse:g}Ns.png", title, foot))
    return out


def _push_maps(study, table: pd.DataFrame, folder: Path) -> list[Path]:
    """One push map (:func:`plot_push_map`) per push point, direction
    and imperfection; backward pushes are drawn with |force|."""
    from lab.core import models

    model = getattr(models, study.model.builder)(**dict(study.model.params))
    t = table.assign(direction=np.sign(table["force_N"]).replace(0, 1.0))
    t = t.assign(force_N=t["force_N"].abs())
    groups = ["push_link", "push_at_frac", "direction"]
    if "imperfection" in t:
        groups.append("imperfection")
    out = []
    for key, g in t.groupby(groups, sort=True):
        link, at, sign = key[:3]
        side = "from behind" if sign > 0 else "from the front"
        where = f"push on link {link} at {at:g} of its length, {side}"
        if len(key) > 3:
            where += f", {key[3]}"
        name = slug(
            "push_map", f"link{link}", f"at{at:g}", "fwd" if sign > 0 else "back", *key[3:]
        )
        out.append(plot_push_map(g, folder / f"{name}.png", model, f"{study.name}: {where}"))
    return out


def plot_push_map(table: pd.DataFrame, path: str | Path, model=None, title: str = "") -> Path:
    """One survival region per controller (force x duration) on the same axes, the
    linear inverted pendulum's ankle-strategy curve drawn for reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", "-.", ":"]
    groups = list(table.groupby(["controller", "variant"], sort=True))
    for i, ((ctrl, variant), df) in enumerate(groups):
        label = ctrl if variant == "default" else f"{ctrl} ({variant})"
        grid = df.pivot_table(index="force_N", columns="duration_s", values="survived")
        F, T = np.meshgrid(grid.index.to_numpy(), grid.columns.to_numpy(), indexing="ij")
        color, style = colors[i % len(colors)], styles[i % len(styles)]
        ax.contourf(T, F, grid.to_numpy(float), levels=[0.5, 1.5], colors=[color], alpha=0.08)
        ax.contour(
            T,
            F,
            grid.to_numpy(float),
            levels=[0.5],
            colors=[color],
            linewidths=2.0,
            linestyles=[style],
        )
        ax.plot([], [], color=color, ls=style, lw=2.0, label=label)
    if model is not None:
        ref = lip_reference(model)
        T = np.geomspace(table["duration_s"].min(), table["duration_s"].max(), 200)
        ax.plot(
            T,
            lip_push_limit_N(T, ref["mass_kg"], ref["com_height_m"], ref["foot_m"]),
            "k--",
            lw=1.2,
            label="LIP ankle strategy, m g d / (z_c (1 - e^{-wT}))",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("push duration [s]")
    ax.set_ylabel("push force [N]")
    ax.set_ylim(float(table["force_N"].min()), float(table["force_N"].max()))
    ax.set_title(title or "survival region per controller", fontsize=10)
    ax.text(0.01, 0.01, "below each curve: recovered", transform=ax.transAxes, fontsize=8)
    ax.legend(fontsize=8)
    return save(fig, path)


def plot_ranking(rank: pd.DataFrame, path: str | Path, title: str = "") -> Path:
    """Grouped bars: the largest survivable impulse per imperfection and controller,
    whiskers over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imps = list(dict.fromkeys(rank["imperfection"]))
    ctrls = list(
        dict.fromkeys(
            rank["controller"] + rank["variant"].map(lambda v: "" if v == "default" else f" ({v})")
        )
    )
    rank = rank.assign(
        label=rank["controller"]
        + rank["variant"].map(lambda v: "" if v == "default" else f" ({v})")
    )
    width = 0.8 / max(1, len(ctrls))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(imps) + 2), 4.2))
    for j, c in enumerate(ctrls):
        sub = rank[rank["label"] == c].set_index("imperfection")
        x = np.arange(len(imps)) + (j - (len(ctrls) - 1) / 2) * width
        y = np.array([sub["max_impulse_Ns"].get(i, np.nan) for i in imps], float)
        lo = y - np.array([sub["max_impulse_min_Ns"].get(i, np.nan) for i in imps], float)
        hi = np.array([sub["max_impulse_max_Ns"].get(i, np.nan) for i in imps], float) - y
        ax.bar(x, y, width, label=c, yerr=[lo, hi], capsize=2)
    ax.set_xticks(np.arange(len(imps)), imps, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("largest survivable impulse [N s]")
    ax.set_title(title or "ranking under each imperfection")
    ax.legend(fontsize=8)
    return save(fig, path)


def human_fit(fit, path) -> Path:
    """A :func:`lab.analysis.human.compare_human` fit: the recording (dots) and the
    simulation at the fit (line) per channel, and the fit error below each."""
    from lab.analysis.human import simulated_channels

    rec = fit.recording
    names = list(rec.channels)
    sim = simulated_channels(fit.trajectory, rec.t, names)
    fig, axes = plt.subplots(2, len(names), figsize=(4 * len(names), 5), sharex=True, squeeze=False)
    for j, n in enumerate(names):
        ax = axes[0, j]
        ax.plot(rec.t, rec.channels[n], ".", ms=2, color="0.5", label="recording")
        ax.plot(fit.trajectory.t, simulated_channels(fit.trajectory, fit.trajectory.t, [n])[n],
                color="C0", label="simulation")  # fmt: skip
        ax.set_title(n)
        ax.legend(fontsize=7)
        err = axes[1, j]
        err.plot(rec.t, sim[n] - rec.channels[n], color="C3", lw=0.8)
        err.set_title(f"fit error, rms {fit.rms[n]:.2g}", fontsize=9)
        err.set_xlabel("t [s]")
    fig.suptitle(
        f"{Path(rec.path).name}: {fit.force_N:.1f} +- {fit.force_se_N:.1f} N for "
        f"{fit.duration_s:.4f} +- {fit.duration_se_s:.4f} s ({fit.impulse_Ns:.2f} N s)"
    )
    return save(fig, path)
