"""Where IPOPT starts a recovery program (:mod:`lab.analysis.recovery`).

The decision vector is ``w = [s; vec Q; vec V; vec C]`` (:func:`lab.trajopt.transcription.
pack`) for the start ``x(0) = s [q_unit; v_unit]`` on the free joints.
:func:`initial_guess` makes it from rest, from a solved motion (any grid, any start:
sampled and refitted as cubic Hermite splines) or from a controller's simulated
response; :func:`moved_onto_ray` moves a neighbouring ray's solution onto this ray,
the first knot exactly and the next ones by a share falling linearly to zero over
``SPREAD`` of the horizon.
"""

from __future__ import annotations

import math

import numpy as np

from lab.analysis.motion import OptimalMotion
from lab.trajopt.transcription import hermite_from_samples, pack, unpack

SPREAD = 0.1  # the moved start's share falls to zero over this fraction of the horizon


def initial_guess(model, d, free, warm_start, scale, q_unit, v_unit, *, impulse=False):
    """IPOPT's start on the grid ``d`` for the start ``scale * [q_unit; v_unit]``:

    * ``warm_start`` None: rest, with the first knot at the start state;
    * an :class:`lab.analysis.motion.OptimalMotion`: its motion at its own scale, its
      first knot moved onto this start (unless ``impulse``: the bound keeps the
      motion's own first knot);
    * a controller name: that controller's simulated response from the start state, or,
      with ``impulse``, to ``Impulse(scale)`` from upright rest (the simulator's step of
      1e-4 s), the first knot set to the start (with ``impulse``: its rates only).
    """
    nf = len(free)
    if isinstance(warm_start, OptimalMotion):
        t = np.linspace(0.0, d.horizon_s, 20 * d.intervals + 1)
        t_old = np.clip(t, 0.0, warm_start.discretization.horizon_s)
        st = warm_start.state_at(t_old)
        Q, V, C = hermite_from_samples(t, st["q"], st["v"], d, free)
        s = warm_start.scale
        if not impulse:
            Q[:, 0], V[:, 0] = q_unit * s, v_unit * s  # its first knot, moved onto this ray
        return pack(s, Q, V, C)
    if warm_start is None:
        Q = np.zeros((nf, d.intervals + 1))
        V = np.zeros_like(Q)
        Q[:, 0], V[:, 0] = q_unit * scale, v_unit * scale
        return pack(scale, Q, V, np.zeros((d.intervals, d.degree - 1, nf)))
    import controllers  # only this start needs the controllers
    from lab.core.disturbances import Impulse
    from lab.sim.simulate import simulate

    t_final = math.ceil(d.horizon_s / 1e-3) * 1e-3
    ctrl = controllers.make(str(warm_start), model)
    if impulse:
        tr = simulate(model, ctrl, Impulse(scale), t_final=t_final, dt=1e-4)
        Q, V, C = hermite_from_samples(tr.t, tr.q, tr.v, d, free)
        V[:, 0] = v_unit * scale  # the NLP's own impulse map (it equals the simulator's)
        return pack(scale, Q, V, C)
    x0 = np.zeros(2 * model.nq)
    x0[free] = q_unit * scale
    x0[[model.nq + i for i in free]] = v_unit * scale
    tr = simulate(model, ctrl, None, t_final=t_final, x0=x0)
    q, v = np.nan_to_num(tr.q), np.nan_to_num(tr.v)  # a fallen trial's record may be NaN
    Q, V, C = hermite_from_samples(tr.t, q, v, d, free)
    Q[:, 0], V[:, 0] = q_unit * scale, v_unit * scale
    return pack(scale, Q, V, C)


def moved_onto_ray(w, warm_start, dvec, d, free) -> np.ndarray:
    """The neighbour ``warm_start``'s decision vector ``w`` with its start moved onto the
    ray ``dvec = [d_q; d_v]`` at the neighbour's scale: the first knot exactly, the next
    knots by a share of the move that falls linearly to zero over ``SPREAD`` of the
    horizon (so that no single interval's continuity absorbs it)."""
    n = len(dvec) // 2
    nf, N = len(free), d.intervals
    s = float(w[0])
    k = unpack(w, nf, N, d.degree)
    dq = s * (dvec[:n][free] - warm_start.direction[:n][free])
    dv = s * (dvec[n:][free] - warm_start.direction[n:][free])
    share = np.clip(1.0 - d.knots_s / (SPREAD * d.horizon_s), 0.0, 1.0)
    Q = k["Q"] + np.outer(dq, share)
    V = k["V"] + np.outer(dv, share)
    return pack(s, Q, V, k["C"])
