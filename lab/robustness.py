"""Robustness results (issue 7): the analytic ankle-strategy push limit, push maps,
and the ranking of controllers under each imperfection beside the ideal case.

The studies themselves are ordinary TOML studies (``studies/robust-*.toml``) run by
:mod:`lab.runner`; the imperfections enter through their ``[sensing]``,
``[actuation]`` and ``[plant]`` sections (:mod:`lab.imperfections`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd


def lip_push_limit_N(duration_s, mass_kg: float, com_height_m: float, foot_m: float, g=9.81):
    """The largest constant force [N] of duration T at the centre of mass of a linear
    inverted pendulum that the ankle strategy alone can stop without a step.

    With the CoP held at the foot's edge ``d`` during the push, the capture point
    ``xi = x + x'/w`` obeys ``xi' = w (xi - d) + F / (m w)``; it must end at or behind
    ``d``, which gives ``F_max(T) = m g d / (z_c (1 - exp(-w T)))``, ``w = sqrt(g / z_c)``.
    As ``T -> 0``, ``F_max T -> m w d``, the impulse limit (21.9 N s for Fig. 4).
    """
    T = np.asarray(duration_s, dtype=float)
    w = math.sqrt(g / com_height_m)
    return mass_kg * g * foot_m / (com_height_m * (1.0 - np.exp(-w * T)))


def lip_reference(model, foot_m: float = 0.1) -> dict:
    """The linear inverted pendulum matched to ``model`` at upright rest."""
    z_c = float(model.com([0.0] * model.nq)[1])
    m = model.total_mass_kg
    w = math.sqrt(model.g / z_c)
    return {"mass_kg": m, "com_height_m": z_c, "foot_m": foot_m, "impulse_limit_Ns": m * w * foot_m}


def plot_push_map(table: pd.DataFrame, path: str | Path, model=None, title: str = "") -> Path:
    """One survival region per controller (force x duration) on the same axes, the
    linear inverted pendulum's ankle-strategy curve drawn for reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lab.plots import save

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


def ranking(table: pd.DataFrame, reference: str = "ideal") -> pd.DataFrame:
    """The largest survivable impulse of every controller under every imperfection
    (median, min and max over seeds), beside its value under ``reference`` (the
    imperfection entry with nothing imperfect), ranked within each imperfection
    (1 = survives the largest push)."""
    if "imperfection" not in table or "max_impulse_Ns" not in table:
        return pd.DataFrame()
    keys = ["controller", "variant", "imperfection"]
    g = table.groupby(keys, sort=False)["max_impulse_Ns"]
    out = pd.DataFrame(
        {
            "max_impulse_Ns": g.median(),
            "max_impulse_min_Ns": g.min(),
            "max_impulse_max_Ns": g.max(),
            "seeds": g.size(),
        }
    ).reset_index()
    ref = out[out["imperfection"] == reference].set_index(["controller", "variant"])
    out["ideal_max_impulse_Ns"] = [
        ref["max_impulse_Ns"].get((c, v), math.nan)
        for c, v in zip(out["controller"], out["variant"])
    ]
    out["fraction_of_ideal"] = out["max_impulse_Ns"] / out["ideal_max_impulse_Ns"]
    # NaN (the search failed at its low end, or erred) ranks last
    out["rank"] = (
        out.groupby("imperfection")["max_impulse_Ns"]
        .rank(ascending=False, method="min", na_option="bottom")
        .astype(int)
    )
    order = {name: i for i, name in enumerate(dict.fromkeys(table["imperfection"]))}
    out["_o"] = out["imperfection"].map(order)
    return out.sort_values(["_o", "rank", "controller"]).drop(columns="_o").reset_index(drop=True)


def plot_ranking(rank: pd.DataFrame, path: str | Path, title: str = "") -> Path:
    """Grouped bars: the largest survivable impulse per imperfection and controller,
    whiskers over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lab.plots import save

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
