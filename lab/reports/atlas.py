"""The atlas's outputs: ``table.csv``, ``coverage.csv``, ``summary.md``, the manifest, one
plot per slice and a coverage bar chart (render what the engine returned; never
simulate: the references are closed forms and one ODE)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from lab.reports import atomic
from lab.reports.export import git_state, to_markdown

# One line style per curve, readable in print without colour.
STYLES = {
    "kernel": dict(color="black", lw=2.2, ls="-"),
    "hip-locked kernel": dict(color="0.45", lw=1.6, ls=(0, (1, 1))),
    "LIP capture region": dict(color="0.6", lw=1.2, ls=(0, (8, 3))),
    "lqr": dict(color="tab:blue", lw=1.3, ls="--", marker="o", ms=2.5),
    "lqr_sat": dict(color="tab:orange", lw=1.3, ls="-.", marker="s", ms=2.5),
    "clqr": dict(color="tab:green", lw=1.3, ls=(0, (3, 1, 1, 1, 1, 1)), marker="^", ms=2.5),
    "copr": dict(color="tab:red", lw=1.3, ls=(0, (5, 2)), marker="v", ms=2.5),
    "copr_hip": dict(color="tab:purple", lw=1.3, ls="-", marker="D", ms=2.5),
}
AXES = {
    "push": ("v_ankle [rad/s]", "v_hip [rad/s]"),
    "lean": ("ankle angle / (d / l)", "ankle rate / (w d / l)"),
}


def references(model, slice_name: str, foot, angles) -> dict[str, np.ndarray]:
    """``s(theta)`` of the hip-locked kernel and the LIP capture region on ``angles``, in
    the slice's scaled coordinates (NaN where the reference has no state on the ray)."""
    from lab.analysis.kernel import slice_basis
    from lab.analysis.references import HipLockedKernel, lip_capture_scale

    B = slice_basis(model, slice_name, foot)
    hk = HipLockedKernel.from_model(model, foot)
    n = model.nq
    l = hk.pendulum.com_m
    hip, lip = [], []
    for a in angles:
        x = B @ np.array([math.cos(a), math.sin(a)])
        q0, v0 = x[0], x[n]
        locked_ok = abs(x[n - 1]) < 1e-12 and abs(x[2 * n - 1]) < 1e-12
        hip.append(hk.ray_scale(q0, v0) if locked_ok and (q0 or v0) else math.nan)
        # the LIP: the CoM's horizontal position l q and rate J_c v (upright)
        jc = _com_jacobian(model)
        lip.append(
            lip_capture_scale(float(jc @ x[:n]) / l, float(jc @ x[n:]) / l, l, foot, model.g)
        )
    return {"hip-locked kernel": np.array(hip), "LIP capture region": np.array(lip)}


def _com_jacobian(model) -> np.ndarray:
    """d x_CM / dq at upright, by central differences (1e-6 rad: rounding ~1e-10)."""
    n, e = model.nq, 1e-6
    out = np.zeros(n)
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = e
        out[i] = (model.com(dq)[0] - model.com(-dq)[0]) / (2 * e)
    return out


def summary_text(full: pd.DataFrame, cover: pd.DataFrame) -> str:
    """Which controller covers most in each slice, and where only a hip strategy
    recovers: lean rays where the kernel lies beyond the hip-locked kernel (by more than
    2 %, the grid's error), and the controllers that recover beyond it there."""
    lines = []
    for sl, g in cover.groupby("slice", sort=False):
        best = g.sort_values("coverage", ascending=False).iloc[0]
        lines.append(
            f"- {sl}: {best['controller']} covers most, {best['coverage']:.1%} of the kernel "
            "(" + ", ".join(f"{r.controller} {r.coverage:.1%}" for r in g.itertuples()) + ")"
        )
    lean = full[full["slice"] == "lean"]
    hip = lean[lean["controller"] == "hip-locked kernel"].set_index("angle_rad")["scale"]
    kern = lean[lean["controller"] == "kernel"].set_index("angle_rad")["scale"]
    if len(hip) and len(kern):
        beyond = [a for a in kern.index if a in hip.index and kern[a] > 1.02 * hip[a]]
        deg = ", ".join(f"{math.degrees(a):.0f}" for a in beyond)
        lines.append(
            f"- lean: only a hip strategy recovers beyond the hip-locked kernel on "
            f"{len(beyond)} of {len(kern)} rays (angles [deg]: {deg or 'none'})"
        )
        for ctrl, g in lean.groupby("controller", sort=False):
            if ctrl in ("kernel", "hip-locked kernel", "LIP capture region"):
                continue
            g = g.set_index("angle_rad")["scale"]
            n = sum(1 for a in beyond if a in g.index and g[a] > 1.02 * hip[a])
            lines.append(f"  - {ctrl} recovers beyond the hip-locked kernel on {n} of them")
    return "\n".join(lines)


def write_atlas(spec, result, folder: Path, stats, store=None, latex=None) -> Path:
    """Write the atlas study's folder from its ``result`` (a
    :class:`lab.engine.table.StudyTable` whose ``extra`` holds the ``coverage``); the
    store and ``latex`` are the other writers' and unused here."""
    from lab.analysis.kernel import ray_angles
    from lab.core.models import make_model

    table, cover = result.table, result.extra["coverage"]
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model = make_model(spec.model["builder"], spec.model["params"])
    refs = {}
    for sl in spec.slices:
        refs[sl] = references(model, sl, spec.foot, ray_angles(spec.rays))
    extra = []
    for sl in spec.slices:
        part = table[(table["slice"] == sl) & (table["controller"] == "kernel")]
        for name, s in refs[sl].items():
            for a, v in zip(ray_angles(spec.rays), s, strict=True):
                k = part.loc[np.isclose(part["angle_rad"], a), "kernel_scale"]
                ks = float(k.iloc[0]) if len(k) else math.nan
                extra.append(
                    {
                        "slice": sl,
                        "angle_rad": float(a),
                        "controller": name,
                        "scale": v,
                        "kernel_scale": ks,
                        "fraction_of_kernel": v / ks if ks else math.nan,
                    }
                )
    full = pd.concat([table, pd.DataFrame(extra)], ignore_index=True)
    atomic.write_csv(folder / "table.csv", full, index=False)
    atomic.write_csv(folder / "coverage.csv", cover, index=False)
    text = summary_text(full, cover)
    atomic.write_text(
        folder / "summary.md",
        f"# {spec.title}\n\n{text}\n\n## coverage\n\n{to_markdown(cover)}\n",
    )
    manifest = {
        "study": spec.name,
        "file": spec.file,
        "resolved": spec.resolved,
        "git": git_state(),
        "fingerprint": stats.fingerprint,
        "executor": stats.executor,
        "computed": stats.computed,
        "from_store": stats.from_store,
        "errors": stats.errors,
        "wall_s": stats.wall_s,
    }
    atomic.write_text(folder / "manifest.json", json.dumps(manifest, indent=2, default=str) + "\n")
    dense = np.linspace(0.0, 2 * math.pi, 721)
    for sl in spec.slices:
        curves = references(model, sl, spec.foot, dense)
        plot_slice(full[full["slice"] == sl], sl, folder / f"atlas-{sl}.png", (dense, curves))
    plot_coverage(cover, folder / "coverage.png")
    return folder


def plot_slice(part: pd.DataFrame, slice_name: str, path: Path, dense=None) -> None:
    """One slice in two panels: left, every region as a closed polar curve in the slice's
    scaled coordinates; right, the same rays as ``s`` against the ray's angle on a
    logarithmic axis, where the regions near the origin (every controller's, on the push
    slice's long thin kernel) and the spikes of the kernel's long direction can both be
    read.  The references from ``dense = (angles, {name: s})`` where given (smooth
    curves)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axr) = plt.subplots(1, 2, figsize=(11.5, 5.4), width_ratios=[1.0, 1.15])
    kern = part[part["controller"] == "kernel"]
    lim = 1.15 * float(np.nanmax(kern["scale"])) if len(kern) else 1.0
    order = ["kernel", "hip-locked kernel", "LIP capture region"]
    names = order + [n for n in dict.fromkeys(part["controller"]) if n not in order]
    positive = []
    for name in names:
        g = part[part["controller"] == name].sort_values("angle_rad")
        th, s = g["angle_rad"].to_numpy(), g["scale"].to_numpy(dtype=float)
        if dense is not None and name in dense[1] and slice_name == "lean":
            th, s = dense[0], np.asarray(dense[1][name], dtype=float)
        if not len(th):
            continue
        s = np.minimum(s, 3 * lim)  # an unbounded strip (the LIP) is cut off-plot
        x, y = s * np.cos(th), s * np.sin(th)
        points_only = name == "hip-locked kernel" and slice_name == "push"
        if len(x) and not points_only:
            x, y = np.append(x, x[0]), np.append(y, y[0])
        style = dict(STYLES.get(name, dict(color="0.3", lw=1.0, ls=":")))
        if points_only:
            style.update(marker="X", ms=9, ls="none")  # the hip locked: only v_hip = 0
        ax.plot(x, y, label=name, **style)
        deg, sr = np.degrees(th), np.where(s > 0, s, np.nan)
        if len(deg) and not points_only and deg[-1] < deg[0] + 360.0 - 1e-9:
            deg, sr = np.append(deg, deg[0] + 360.0), np.append(sr, sr[0])  # the circle closed
        axr.plot(deg, sr, label=name, **style)
        positive.extend(s[np.isfinite(s) & (s > 0)])
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.85", lw=0.6, zorder=0)
    ax.axvline(0, color="0.85", lw=0.6, zorder=0)
    ax.set_xlabel(AXES[slice_name][0])
    ax.set_ylabel(AXES[slice_name][1])
    ax.set_title(f"{slice_name} slice: the regions")
    axr.set_yscale("log")
    if positive:
        axr.set_ylim(0.8 * min(positive), 1.25 * min(max(positive), 3 * lim))
    axr.set_xlim(0, 360)
    axr.set_xticks(np.arange(0, 361, 45))
    axr.grid(True, which="both", color="0.9", lw=0.5)
    axr.set_xlabel("ray angle [deg] (0: along the first axis, 90: along the second)")
    axr.set_ylabel("largest recoverable s along the ray (log)")
    axr.set_title("every ray: where each strategy stops")
    handles, labels = axr.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(8, len(labels)), fontsize=8)
    fig.suptitle(f"atlas, {slice_name} slice")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    try:
        atomic.savefig(fig, path, dpi=130)
    finally:
        plt.close(fig)


def plot_coverage(cover: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    slices = list(dict.fromkeys(cover["slice"]))
    ctrls = list(dict.fromkeys(cover["controller"]))
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    w = 0.8 / max(1, len(slices))
    hatches = ["", "//", "xx", ".."]
    for i, sl in enumerate(slices):
        g = cover[cover["slice"] == sl].set_index("controller")
        vals = [float(g["coverage"].get(c, math.nan)) for c in ctrls]
        ax.bar(
            np.arange(len(ctrls)) + (i - (len(slices) - 1) / 2) * w,
            vals,
            w,
            label=sl,
            color=["0.35", "0.75"][i % 2],
            hatch=hatches[i % len(hatches)],
            edgecolor="black",
        )
    ax.set_xticks(np.arange(len(ctrls)), ctrls)
    ax.set_ylabel("coverage (area / kernel area)")
    ax.set_ylim(0, 1.05)
    ax.axhline(1.0, color="black", lw=0.8, ls="--")
    ax.legend(title="slice")
    fig.tight_layout()
    try:
        atomic.savefig(fig, path, dpi=140)
    finally:
        plt.close(fig)
