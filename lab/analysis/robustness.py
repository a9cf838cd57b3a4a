"""Robustness results: the analytic ankle-strategy push limit, push maps,
and the ranking of controllers under each imperfection beside the ideal case.

The studies themselves are ordinary TOML studies (``studies/robust-*.toml``) run by
:mod:`lab.engine.runner`; the imperfections enter through their ``[sensing]``,
``[actuation]`` and ``[plant]`` sections (:mod:`lab.sim.imperfections`).
"""

from __future__ import annotations

import math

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
