"""The human-balance comparison (Section III.B, Table II, Fig. 10), and fitting the
push behind a user's own recording.

**Fig. 10** (:func:`paper_fig10`): the Table II double pendulum (25 kg, 45 kg, 0.9 m,
0.5 m; centres of mass mid-link, uniform rods), pushed from behind by 205 N for
0.1 s at the middle of its upper link, balanced by the CoP regulator with Table II's
gains (k_CMp = 100, k_CMd = 5, k_CoP = 100, K_tau = diag(1e4, 1e4)) and the paper's
foot [-0.1, 0.1] m.  The paper gives no LQR weights for this model; we use the only
ones it gives, Section III's Q = diag(1e4, 1e6, 1, 10), R = diag(100, 100)
(:data:`Q_FIG10`, :data:`R_FIG10`), with the LQR designed on the Table II model.

**A recording** (:func:`load_recording`) is a CSV file with a header row and these
columns (any order; other columns are ignored; lines starting with ``#`` are
comments):

``t_s``
    time [s], increasing; ``t_s = 0`` is the onset of the push.  Rows with
    ``t_s < 0`` are quiet stance: they are not fitted, and with ``baseline=True``
    their mean is subtracted from every channel first.
``ankle_rad``
    angle [rad] of the line from the ankles (the centre point between the feet) to
    the middle of the hips, from vertical, positive when the hips move forward
    (toward +x, the direction of a push from behind): the model's ``q[0]``.
``hip_rad``
    angle [rad] of the line from the hips to the middle of the shoulders, relative
    to the ankle-hip line, positive when the trunk pitches forward: ``q[1]``.
``cop_m`` (optional)
    centre of pressure [m], forward of the ankles, from the force plates.

**The fit** (:func:`compare_human`): the push magnitude and duration that minimise
the squared difference between the simulated and recorded channels, each channel
weighted by the inverse of its noise level, estimated from the recording itself
(:func:`noise_std`); the standard errors come from the Jacobian at the optimum.
The push acts at the middle of the upper link from ``t = 0``, as in Table II.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from lab.core.paper import DATA_DIR, paper_data

EXAMPLE_CSV = DATA_DIR / "human_example.csv"

FOOT_M = (-0.1, 0.1)  # [m] the paper's CoP interval (Section III)
T_FINAL_S = 3.0  # [s] Fig. 10's time axis
# The LQR weights: Section III's, the only ones the paper gives (see module doc).
Q_FIG10 = (1e4, 1e6, 1.0, 10.0)
R_FIG10 = (100.0, 100.0)
COLUMNS = ("t_s", "ankle_rad", "hip_rad")
OPTIONAL = ("cop_m",)

# How data/human_example.csv was made (make_example_recording's defaults).
EXAMPLE_TRUTH = {"force_N": 180.0, "duration_s": 0.12}
EXAMPLE_NOISE = {"ankle_rad": 0.003, "hip_rad": 0.003, "cop_m": 0.002}  # standard deviations
EXAMPLE_RATE_HZ = 100.0  # a motion-capture rate
EXAMPLE_SEED = 2007


@functools.cache
def table_ii() -> dict:
    """Table II, as transcribed in data/paper.toml."""
    return paper_data()["table_II"]


def table_ii_model():
    """The Table II double pendulum."""
    from lab.core.models import double_pendulum

    t = table_ii()
    return double_pendulum(t["m1_kg"], t["m2_kg"], t["L1_m"], t["L2_m"], name="table_II")


def table_ii_controller(model, Q=Q_FIG10, R=R_FIG10):
    """The CoP regulator with Table II's gains on ``model``."""
    import controllers

    t = table_ii()
    return controllers.make(
        "copr", model, Q=Q, R=R, k_CMp=t["k_CMp"], k_CMd=t["k_CMd"], k_CoP=t["k_CoP"],
        K_tau=tuple(t["K_tau_diag"]), foot_m=FOOT_M,
    )  # fmt: skip


@functools.cache
def _default_pair():
    model = table_ii_model()
    return model, table_ii_controller(model)


def simulate_push(force_N: float, duration_s: float, t_final: float = T_FINAL_S, dt=1e-4):
    """The Table II model and controller (built once) pushed by ``force_N`` for
    ``duration_s`` at the middle of the upper link from t = 0."""
    from lab.core.disturbances import Push
    from lab.sim.simulate import simulate

    model, ctrl = _default_pair()
    return simulate(model, ctrl, Push(force_N, duration_s), t_final=t_final, dt=dt)


def _peak(t, y):
    k = int(np.argmax(np.abs(y)))
    return float(y[k]), float(t[k])


def fig10_summary(tr) -> dict:
    """Peaks (signed value at the largest magnitude, and when) of the ankle and hip
    angles and of the CoP, its range, and the outcome."""
    ankle, ankle_t = _peak(tr.t, tr.q[:, 0])
    hip, hip_t = _peak(tr.t, tr.q[:, 1])
    cop, cop_t = _peak(tr.t, tr.cop)
    return {
        "recovered": tr.recovered,
        "failure": tr.failure or "",
        "ankle_peak_rad": ankle,
        "ankle_peak_s": ankle_t,
        "hip_peak_rad": hip,
        "hip_peak_s": hip_t,
        "cop_peak_m": cop,
        "cop_peak_s": cop_t,
        "cop_min_m": float(tr.monitor["cop_min"].min()),
        "cop_max_m": float(tr.monitor["cop_max"].max()),
        "ankle_final_rad": float(tr.q[-1, 0]),
        "hip_final_rad": float(tr.q[-1, 1]),
    }


def paper_fig10(force_N: float | None = None, duration_s: float | None = None) -> dict:
    """Study ``paper-fig10``: Table II's push (or the one given) -> ``{"name",
    "summary", "trajectory"}``."""
    t = table_ii()
    F = t["push_force_N"] if force_N is None else force_N
    T = t["push_duration_s"] if duration_s is None else duration_s
    tr = simulate_push(F, T)
    return {
        "name": "paper-fig10",
        "title": f"Fig. 10: Table II double pendulum, {F:g} N for {T:g} s",
        "summary": {"force_N": F, "duration_s": T, **fig10_summary(tr)},
        "trajectory": tr,
    }


# --- recordings ---------------------------------------------------------------------


@dataclass(frozen=True)
class Recording:
    """A loaded recording: time [s] and channels (``ankle_rad``, ``hip_rad`` and
    optionally ``cop_m``), rows with ``t_s >= 0`` only."""

    t: np.ndarray
    channels: dict[str, np.ndarray]
    path: str = ""
    baseline: dict[str, float] = field(default_factory=dict)


def load_recording(path, baseline: bool = False) -> Recording:
    """Read a recording (format in the module docstring); raise ``ValueError`` naming
    the file and the problem."""
    path = Path(path)
    try:
        df = pd.read_csv(path, comment="#", skipinitialspace=True)
    except (OSError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise ValueError(f"{path}: cannot read the recording: {err}") from None
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(
            f"{path}: missing column(s) {missing}; a recording needs {list(COLUMNS)} "
            f"(and optionally {list(OPTIONAL)}), found {list(df.columns)}"
        )
    names = [c for c in COLUMNS[1:] + OPTIONAL if c in df.columns]
    data = df[["t_s", *names]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    if not np.isfinite(data).all():
        row = int(np.flatnonzero(~np.isfinite(data).all(axis=1))[0])
        column = ["t_s", *names][int(np.flatnonzero(~np.isfinite(data[row]))[0])]
        raise ValueError(
            f"{path}: row {row + 1}, column {column}, has a missing or non-numeric value"
        )
    t = data[:, 0]
    if t.size < 2 or not (np.diff(t) > 0).all():
        raise ValueError(f"{path}: t_s must increase strictly, over at least two rows")
    base = {}
    if baseline:
        pre = t < 0
        if not pre.any():
            raise ValueError(f"{path}: baseline=True needs quiet-stance rows with t_s < 0")
        base = {n: float(data[pre, i + 1].mean()) for i, n in enumerate(names)}
    keep = t >= 0
    if keep.sum() < 4:
        raise ValueError(f"{path}: fewer than 4 rows with t_s >= 0 (after the push onset)")
    chans = {n: data[keep, i + 1] - base.get(n, 0.0) for i, n in enumerate(names)}
    return Recording(t=t[keep], channels=chans, path=str(path), baseline=base)


def noise_std(y: np.ndarray) -> float:
    """Noise standard deviation of a smooth signal plus white noise, from its second
    differences (which cancel the smooth part, and have 6 sigma^2 variance), by the
    median absolute deviation, so the few fast samples after the push do not count."""
    d2 = np.diff(np.asarray(y, float), n=2)
    mad = np.median(np.abs(d2 - np.median(d2)))
    return float(1.4826 * mad / math.sqrt(6.0))


def simulated_channels(tr, t: np.ndarray, names) -> dict[str, np.ndarray]:
    """The trajectory's ``ankle_rad``, ``hip_rad``, ``cop_m`` at the times ``t``."""
    src = {"ankle_rad": tr.q[:, 0], "hip_rad": tr.q[:, 1], "cop_m": tr.cop}
    return {n: np.interp(t, tr.t, src[n]) for n in names}


@dataclass
class HumanFit:
    """The push that best explains a recording, with standard errors from the
    Jacobian at the optimum (scaled by the reduced chi-square)."""

    force_N: float
    duration_s: float
    force_se_N: float
    duration_se_s: float
    impulse_Ns: float
    impulse_se_Ns: float
    correlation: float
    rms: dict[str, float]  # fit error per channel, in its unit
    noise: dict[str, float]  # noise std per channel, estimated from the recording
    reduced_chi2: float
    n_simulations: int
    success: bool
    message: str
    recording: Recording
    trajectory: object = None

    def summary(self) -> dict:
        out = {
            "force_N": self.force_N,
            "force_se_N": self.force_se_N,
            "duration_s": self.duration_s,
            "duration_se_s": self.duration_se_s,
            "impulse_Ns": self.impulse_Ns,
            "impulse_se_Ns": self.impulse_se_Ns,
            "correlation": self.correlation,
            "reduced_chi2": self.reduced_chi2,
            "n_simulations": self.n_simulations,
            "success": self.success,
        }
        for name, val in self.rms.items():
            out[f"rms_{name}"] = val
        return out


def _t_final(t_max: float, dt: float, record_dt: float = 1e-3) -> float:
    """A trial length covering ``t_max`` that is a whole number of steps and records."""
    step = max(dt, record_dt)
    return round(math.ceil(t_max / step - 1e-9) * step, 9)


def compare_human(
    path,
    guess=None,
    baseline: bool = False,
    dt: float = 1e-4,
) -> HumanFit:
    """Fit the push magnitude [N] and duration [s] behind the recording at ``path``
    by least squares over the simulated response (module docstring).  ``guess``
    defaults to Table II's 205 N / 0.1 s.  The plot of a fit:
    :func:`lab.reports.plots.human_fit`."""
    from scipy.optimize import least_squares

    rec = load_recording(path, baseline=baseline)
    names = list(rec.channels)
    noise = {n: noise_std(rec.channels[n]) for n in names}
    for n, s in noise.items():
        if not s > 0:
            raise ValueError(f"{rec.path}: channel {n} has no measurable noise or variation")
    y = np.concatenate([rec.channels[n] / noise[n] for n in names])
    t_final = _t_final(float(rec.t[-1]), dt)
    t = table_ii()
    x0 = np.array(guess if guess is not None else (t["push_force_N"], t["push_duration_s"]), float)
    count = [0]

    def residual(p):
        count[0] += 1
        tr = simulate_push(p[0], p[1], t_final=t_final, dt=dt)
        sim = simulated_channels(tr, rec.t, names)
        r = np.concatenate([sim[n] / noise[n] for n in names]) - y
        return np.where(np.isfinite(r), r, 1e6)  # a diverged simulation: a bad fit

    res = least_squares(
        residual,
        x0,
        x_scale=[100.0, 0.05],  # [N], [s]: the size of a human push (Table II)
        diff_step=1e-4,  # relative; the response is smooth in both (Push.per_step)
        bounds=([1.0, 0.005], [5000.0, 2.0]),
    )
    dof = max(res.fun.size - 2, 1)
    chi2 = float(2 * res.cost / dof)
    cov = np.linalg.pinv(res.jac.T @ res.jac) * chi2
    se = np.sqrt(np.diag(cov))
    F, T = (float(v) for v in res.x)
    g = np.array([T, F])  # gradient of F * T
    tr = simulate_push(F, T, t_final=t_final, dt=dt)
    sim = simulated_channels(tr, rec.t, names)
    fit = HumanFit(
        force_N=F,
        duration_s=T,
        force_se_N=float(se[0]),
        duration_se_s=float(se[1]),
        impulse_Ns=F * T,
        impulse_se_Ns=float(math.sqrt(g @ cov @ g)),
        correlation=float(cov[0, 1] / (se[0] * se[1])) if se.all() else math.nan,
        rms={n: float(np.sqrt(np.mean((sim[n] - rec.channels[n]) ** 2))) for n in names},
        noise=noise,
        reduced_chi2=chi2,
        n_simulations=count[0] + 1,
        success=bool(res.success),
        message=str(res.message),
        recording=rec,
        trajectory=tr,
    )
    return fit


def make_example_recording(
    path=EXAMPLE_CSV,
    force_N: float = EXAMPLE_TRUTH["force_N"],
    duration_s: float = EXAMPLE_TRUTH["duration_s"],
    noise=EXAMPLE_NOISE,
    rate_hz: float = EXAMPLE_RATE_HZ,
    t_final: float = T_FINAL_S,
    seed: int = EXAMPLE_SEED,
) -> pd.DataFrame:
    """Write the synthetic recording shipped as data/human_example.csv: the Table II
    simulation under the given push, sampled at ``rate_hz``, plus Gaussian noise of
    the given standard deviations from ``numpy.random.default_rng(seed)``."""
    tr = simulate_push(force_N, duration_s, t_final=t_final)
    t = np.round(np.arange(0.0, t_final + 0.5 / rate_hz, 1.0 / rate_hz), 9)
    names = ["ankle_rad", "hip_rad", "cop_m"]
    sim = simulated_channels(tr, t, names)
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({"t_s": t})
    for n in names:
        df[n] = sim[n] + rng.normal(0.0, noise[n], t.size)
    header = (
        "# Synthetic recording made by balance-lab (lab/human.py, make_example_recording),\n"
        "# not a human: the Table II double pendulum with the CoP regulator (Table II gains,\n"
        f"# Q = diag{Q_FIG10}, R = diag{R_FIG10}), pushed by {force_N:g} N for {duration_s:g} s\n"
        f"# at the middle of the upper link from t = 0, sampled at {rate_hz:g} Hz, plus\n"
        f"# Gaussian noise (std: ankle {noise['ankle_rad']:g} rad, hip {noise['hip_rad']:g} "
        f"rad, CoP {noise['cop_m']:g} m)\n"
        f"# from numpy.random.default_rng({seed}).  Columns: see lab/human.py.\n"
    )
    with open(path, "w") as f:
        f.write(header)
        df.to_csv(f, index=False, float_format="%.6f")
    return df
