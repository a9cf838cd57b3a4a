"""Compiled closed-loop rollouts: the simulator's hot path, with no Python per step.

A step advances ``[q; v; z]`` by one fixed RK4 step of Eq. (1) with the controller's
law (continuous controllers) or a held torque (sampled ones).  The disturbance enters
through per-step inputs: ``fx`` (horizontal force on each channel, [N]) and ``p``
(horizontal impulse, [N s], applied at the start of the step as v+ = v + M^-1 J^T p).
A channel is a point ``at`` on a link selected by the one-hot column ``W``.  Many steps
are chained with ``Function.mapaccum`` into one Function.

Like :mod:`lab.core.models`, this is a builder: symbols are created here and nowhere else.
Compiled rollouts are cached per controller, so a sweep compiles each once.
"""

from __future__ import annotations

import weakref

import casadi as ca

from lab.core.integrators import rk4
from lab.core.jit import JIT_DIR as _JIT_DIR  # noqa: F401  (kept importable from here)
from lab.core.jit import Buffered, compile_function, forget_at_exit, jit_enabled  # noqa: F401

_CACHE: weakref.WeakKeyDictionary[object, dict] = weakref.WeakKeyDictionary()


class _Pair:
    """Cache owner for one (controller, plant) pair: the closed loop depends on both."""


_PAIRS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
forget_at_exit(_CACHE)  # the compiled rollouts go before the JIT folder does
forget_at_exit(_PAIRS)


def owner(controller, plant):
    """The cache owner of ``controller`` closed around ``plant`` (which may differ from
    the model the controller was designed on); it lives as long as both do."""
    by_plant = _PAIRS.setdefault(controller, weakref.WeakKeyDictionary())
    return by_plant.setdefault(plant, _Pair())


def _cached(owner, key, build):
    store = _CACHE.setdefault(owner, {})
    if key not in store:
        store[key] = build()
    return store[key]


def _force_basis(model, q, W, at):
    """(nq, n_ch): generalized force of a unit horizontal force on each channel."""
    n, n_ch = W.shape
    cols = []
    for c in range(n_ch):
        col = ca.DM.zeros(n, 1)
        for k in range(n):
            J = getattr(model.fn, f"point{k}")(q, ca.DM.zeros(n), at[c])[2]
            col = col + W[k, c] * J[0, :].T
        cols.append(col)
    return ca.horzcat(*cols)


def _symbols(model, n_ch, nz):
    n = model.nq
    return dict(
        x=ca.SX.sym("x", 2 * n + nz),
        tau=ca.SX.sym("tau", n),
        fx=ca.SX.sym("fx", n_ch),
        p=ca.SX.sym("p", n_ch),
        W=ca.SX.sym("W", n, n_ch),
        at=ca.SX.sym("at", n_ch),
    )


def _step_expr(model, s, dt, torque_and_zdot):
    """One RK4 step of [q; v; z] after the step's impulse, and the step's monitor
    [cop, f_normal, f_tangent] at its start (after the impulse, with its force)."""
    n = model.nq
    x = s["x"]
    q, v = x[:n], x[n : 2 * n]
    G = _force_basis(model, q, s["W"], s["at"])
    v = v + ca.solve(model.fn.M(q), ca.mtimes(G, s["p"]))
    x = ca.vertcat(q, v, x[2 * n :])

    def f(xx):
        qq, vv = xx[:n], xx[n : 2 * n]
        tau, zdot = torque_and_zdot(xx)
        Q = ca.mtimes(_force_basis(model, qq, s["W"], s["at"]), s["fx"])
        a = model.fn.forward_dynamics(qq, vv, tau, Q)
        return ca.vertcat(vv, a, zdot)

    tau0, _ = torque_and_zdot(x)
    cop, fn, ft, _ = _outputs_expr(model, dict(s, x=x), tau0)
    return rk4(f, x, dt), ca.vertcat(cop, fn, ft)


def _outputs_expr(model, s, tau):
    n = model.nq
    q, v = s["x"][:n], s["x"][n : 2 * n]
    G = _force_basis(model, q, s["W"], s["at"])
    Q = ca.mtimes(G, s["fx"])
    f_ext = ca.vertcat(ca.sum1(s["fx"]), 0)
    cop, fn, ft, com = model.fn.outputs(q, v, tau, Q, f_ext)
    return [cop, fn, ft, com]


OUTPUT_NAMES = ["cop", "f_normal", "f_tangent", "com"]
MONITOR_NAMES = ["cop_min", "cop_max", "f_normal_min", "slip_max"]


def _reduce_monitor(m):
    """Per-chunk [min cop, max cop, min f_normal, max |f_t / f_n|] of per-step rows."""
    return ca.vertcat(
        ca.mmin(m[0, :]), ca.mmax(m[0, :]), ca.mmin(m[1, :]), ca.mmax(ca.fabs(m[2, :] / m[1, :]))
    )


def _chunked(step, nx, n_ch, k, extra_in):
    """A Function advancing ``k`` steps: (x, fx, p, W, at[, ...]) -> (x_end, monitor)."""
    x = ca.MX.sym("x", nx)
    fx = ca.MX.sym("fx", n_ch, k)
    p = ca.MX.sym("p", n_ch, k)
    W = ca.MX.sym("W", step.size_in("W"))
    at = ca.MX.sym("at", n_ch)
    extra = [ca.MX.sym(name, step.size_in(name)) for name in extra_in]
    args = {"x": x, "fx": fx, "p": p, "W": W, "at": at, **dict(zip(extra_in, extra))}
    out = step.mapaccum(k).call(args)
    X, m = out["x_next"], out["monitor"]
    ins = [x] + extra + [fx, p, W, at]
    names = ["x"] + list(extra_in) + ["fx", "p", "W", "at"]
    return ca.Function("chunk", ins, [X[:, -1], _reduce_monitor(m)], names, ["x_end", "monitor"])


def continuous(controller, plant, record_every: int, dt: float, n_ch: int):
    """(chunk, outputs, info_names) for a continuous controller.

    ``chunk(x, fx, p, W, at) -> x_end, monitor`` advances ``record_every`` steps; map it
    with ``mapaccum`` over a trial.  ``outputs(x, fx, W, at) -> tau, cop, f_normal,
    f_tangent, com, info...`` evaluates a recorded sample.
    """
    step, out_fn, info_names = _continuous_parts(controller, plant, dt, n_ch)
    nx = plant.nx + controller.nz
    chunk = _cached(
        owner(controller, plant),
        ("chunk", dt, n_ch, record_every),
        lambda: _chunked(step, nx, n_ch, record_every, []),
    )
    return chunk, out_fn, info_names


def _continuous_parts(controller, plant, dt: float, n_ch: int):
    model = plant

    def build():
        s = _symbols(model, n_ch, controller.nz)
        n = model.nq

        def torque_and_zdot(xx):
            law = controller.law(xx[: 2 * n], xx[2 * n :])
            return law.tau, law.zdot

        x_next, mon = _step_expr(model, s, dt, torque_and_zdot)
        step = compile_function(
            "closed_loop_step",
            [s["x"], s["fx"], s["p"], s["W"], s["at"]],
            [x_next, mon],
            ["x", "fx", "p", "W", "at"],
            ["x_next", "monitor"],
        )
        law = controller.law(s["x"][: 2 * n], s["x"][2 * n :])
        info_names = sorted(law.info)
        outs = [law.tau] + _outputs_expr(model, s, law.tau) + [law.info[k] for k in info_names]
        out_fn = compile_function(
            "closed_loop_outputs",
            [s["x"], s["fx"], s["W"], s["at"]],
            outs,
            ["x", "fx", "W", "at"],
            ["tau"] + OUTPUT_NAMES + [f"info_{k}" for k in info_names],
        )
        return step, out_fn, info_names

    return _cached(owner(controller, plant), ("continuous", dt, n_ch), build)


def step_function(controller, dt: float, n_ch: int):
    """The compiled single closed-loop step on the controller's own model (for
    benchmarks and debugging)."""
    return _continuous_parts(controller, controller.model, dt, n_ch)[0]


def plant(model, dt: float, n_ch: int):
    """(step, jump, outputs) for a sampled controller's plant, torque held.

    ``step(x, tau, fx, p, W, at) -> x_next, monitor``; ``jump(x, p, W, at)`` applies an
    impulse; ``outputs(x, tau, fx, W, at)`` evaluates a recorded sample.
    """

    def build():
        s = _symbols(model, n_ch, 0)
        x_next, mon = _step_expr(model, s, dt, lambda xx: (s["tau"], ca.DM.zeros(0, 1)))
        step = compile_function(
            "plant_step",
            [s["x"], s["tau"], s["fx"], s["p"], s["W"], s["at"]],
            [x_next, mon],
            ["x", "tau", "fx", "p", "W", "at"],
            ["x_next", "monitor"],
        )
        n = model.nq
        q, v = s["x"][:n], s["x"][n:]
        G = _force_basis(model, q, s["W"], s["at"])
        jump = compile_function(
            "impulse_jump",
            [s["x"], s["p"], s["W"], s["at"]],
            [ca.vertcat(q, v + ca.solve(model.fn.M(q), ca.mtimes(G, s["p"])))],
            ["x", "p", "W", "at"],
            ["x_plus"],
        )
        out_fn = compile_function(
            "plant_outputs",
            [s["x"], s["tau"], s["fx"], s["W"], s["at"]],
            _outputs_expr(model, s, s["tau"]),
            ["x", "tau", "fx", "W", "at"],
            OUTPUT_NAMES,
        )
        return step, jump, out_fn

    return _cached(model, ("plant", dt, n_ch), build)


def plant_chunk(model, dt: float, n_ch: int, k: int):
    """``chunk(x, tau, fx, p, W, at) -> x_end, monitor`` over ``k`` steps, torque held."""
    step, _, _ = plant(model, dt, n_ch)
    return _cached(
        model, ("pchunk", dt, n_ch, k), lambda: _chunked(step, model.nx, n_ch, k, ["tau"])
    )


def mapped_accum(fn, n: int, owner, key):
    """``fn.mapaccum(n)``, cached."""
    return _cached(owner, ("mapaccum", key, n), lambda: fn.mapaccum(n))


def mapped(fn, n: int, owner, key):
    """``fn.map(n)``, cached."""
    return _cached(owner, ("map", key, n), lambda: fn.map(n))


def measured(model, controller, dt: float, n_ch: int, lagged: bool):
    """(step, outputs, info_names) for the imperfect path (:mod:`lab.sim.imperfections`).

    The state is ``[q; v; z; tau_a]``: the plant, the controller's own state (continuous
    controllers) and, when ``lagged``, the actuator's torque.  The controller sees the
    held measurement ``y``; a sampled controller's command ``u`` is an input.  The
    command is clamped to ``lim``; with a lag, ``dtau_a/dt = clip((sat(u) - tau_a) /
    lag_s, -rate, rate)``.  ``act = [lim; rate; 1 / lag_s]`` is an input, so a sweep
    over limits compiles once.

    ``step(x, y, u, act, fx, p, W, at) -> x_next, monitor``;
    ``outputs(x, y, u, act, fx, W, at) -> tau, cop, f_normal, f_tangent, com, info...``.
    """
    continuous = controller is not None
    nz = controller.nz if continuous else 0
    n, nu = model.nq, model.nu
    n_act = nu if lagged else 0

    def build():
        s = _symbols(model, n_ch, nz + n_act)
        y = ca.SX.sym("y", 2 * n)
        u = ca.SX.sym("u", nu)
        act = ca.SX.sym("act", 2 * nu + 1)
        lim, rate, inv_lag = act[:nu], act[nu : 2 * nu], act[2 * nu]

        def command(xx):
            if continuous:
                law = controller.law(y, xx[2 * n : 2 * n + nz])
                return law.tau, law.zdot, law.info
            return u, ca.DM.zeros(0, 1), {}

        def torque_and_zdot(xx):
            tau_cmd, zdot, _ = command(xx)
            sat = ca.fmin(ca.fmax(tau_cmd, -lim), lim)
            if not n_act:
                return sat, zdot
            tau_a = xx[2 * n + nz :]
            rate_a = ca.fmin(ca.fmax((sat - tau_a) * inv_lag, -rate), rate)
            return tau_a, ca.vertcat(zdot, rate_a)

        x_next, mon = _step_expr(model, s, dt, torque_and_zdot)
        step = compile_function(
            "measured_step",
            [s["x"], y, u, act, s["fx"], s["p"], s["W"], s["at"]],
            [x_next, mon],
            ["x", "y", "u", "act", "fx", "p", "W", "at"],
            ["x_next", "monitor"],
        )
        tau, _ = torque_and_zdot(s["x"])
        info = command(s["x"])[2]
        info_names = sorted(info)
        out_fn = compile_function(
            "measured_outputs",
            [s["x"], y, u, act, s["fx"], s["W"], s["at"]],
            [tau] + _outputs_expr(model, s, tau) + [info[k] for k in info_names],
            ["x", "y", "u", "act", "fx", "W", "at"],
            ["tau"] + OUTPUT_NAMES + [f"info_{k}" for k in info_names],
        )
        return step, out_fn, info_names

    return _cached(
        owner(controller, model) if continuous else model, ("measured", dt, n_ch, lagged), build
    )


def measured_chunk(step, nx: int, n_ch: int, k: int, owner, key):
    """``chunk(x, y, u, act, fx, p, W, at) -> x_end, monitor`` over ``k`` steps."""
    return _cached(
        owner, ("mchunk", key, k), lambda: _chunked(step, nx, n_ch, k, ["y", "u", "act"])
    )


def measured_samples(model, controller, dt, n_ch, n_sub, k, n_delay, fd, lagged, period_s):
    """The imperfect path of a continuous controller as one Function per control
    sample, to be chained with ``mapaccum``: the delay line, the noise and the
    finite-difference rates of :class:`lab.sim.imperfections.Measurement`, compiled.

    ``sample(aug, noise, act, fx, p, W, at) -> aug_next, X, monitor, y`` with
    ``aug = [x; z; tau_a; delay line (n_delay states); previous measured q]``; ``fx``
    and ``p`` are the sample's ``n_sub`` steps; ``X`` the records at the sample's start
    and after each of its first ``n_sub / k - 1`` chunks.
    """
    step, _, _ = measured(model, controller, dt, n_ch, lagged)
    pair = owner(controller, model)
    key = ("measured", dt, n_ch, lagged)
    n, nx = model.nq, model.nx
    nxs = nx + controller.nz + (model.nu if lagged else 0)
    chunk = measured_chunk(step, nxs, n_ch, k, pair, key)

    def build():
        _, jump, _ = plant(model, dt, n_ch)
        aug = ca.MX.sym("aug", nxs + n_delay * nx + n)
        noise = ca.MX.sym("noise", nx)
        act = ca.MX.sym("act", 2 * model.nu + 1)
        fx = ca.MX.sym("fx", n_ch, n_sub)
        p = ca.MX.sym("p", n_ch, n_sub)
        W = ca.MX.sym("W", n, n_ch)
        at = ca.MX.sym("at", n_ch)
        xs = aug[:nxs]
        buf = aug[nxs : nxs + n_delay * nx]
        q_prev = aug[nxs + n_delay * nx :]
        # an impulse on the sample instant is seen at once (as in lab.simulate)
        x_post = jump(xs[:nx], p[:, 0], W, at)
        xs_post = ca.vertcat(x_post, xs[nx:])
        p_rest = ca.horzcat(ca.MX.zeros(n_ch, 1), p[:, 1:])
        if n_delay:
            y = buf[:nx] + noise
            buf_next = ca.vertcat(buf[nx:], x_post)
        else:
            y = x_post + noise
            buf_next = buf
        q_next = q_prev
        if fd:
            y = ca.vertcat(y[:n], (y[:n] - q_prev) / period_s)
            q_next = y[:n]
        roll = chunk.mapaccum(n_sub // k)
        Xc, mon = roll(xs_post, y, ca.MX.zeros(model.nu), act, fx, p_rest, W, at)
        X = ca.horzcat(xs_post, Xc[:, :-1]) if n_sub // k > 1 else xs_post
        return ca.Function(
            "measured_sample",
            [aug, noise, act, fx, p, W, at],
            [ca.vertcat(Xc[:, -1], buf_next, q_next), X, mon, y],
            ["aug", "noise", "act", "fx", "p", "W", "at"],
            ["aug_next", "X", "monitor", "y"],
        )

    return _cached(pair, ("msample", key, n_sub, k, n_delay, fd, period_s), build)
