"""lab.analysis.human: Fig. 10 (Section III.B, Table II) and the push fit behind a recording.

Oracles: the push the shipped synthetic recording was made with (its header and
lab.analysis.human.EXAMPLE_TRUTH), the known noise level of a constructed signal, and a
noise-free recording that a correct fit must reproduce exactly.
"""

import math

import matplotlib.colors
import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from lab.analysis import human
from lab.cli import build_parser, main
from lab.reports.plots import human_fit


@pytest.fixture(scope="module")
def fig10():
    return human.paper_fig10()


@pytest.fixture(scope="module")
def fit(tmp_path_factory):
    png = tmp_path_factory.mktemp("human") / "fit.png"
    fit = human.compare_human(human.EXAMPLE_CSV)
    human_fit(fit, png)
    return fit, png


def test_table_ii_model_and_gains(fig10):
    """The model and the controller of Fig. 10 carry Table II's numbers as the paper
    prints them (25 kg, 45 kg, 0.9 m, 0.5 m; k_CMp 100, k_CMd 5, k_CoP 100, K_tau
    diag[1e4, 1e4]; the push 205 N for 0.1 s)."""
    model = human.table_ii_model()
    ctrl = human.table_ii_controller(model)
    masses = [link.mass_kg for link in model.params.links]
    lengths = [link.length_m for link in model.params.links]
    assert masses == [25.0, 45.0] and lengths == [0.9, 0.5]
    assert ctrl.model is model
    assert (ctrl.k_CMp, ctrl.k_CMd, ctrl.k_CoP) == (100.0, 5.0, 100.0)
    np.testing.assert_array_equal(ctrl.K_tau, np.diag([1e4, 1e4]))
    s = fig10["summary"]
    assert (s["force_N"], s["duration_s"]) == (205.0, 0.1)


def test_fig10_recovers_with_the_hip_strategy(fig10):
    """Section III.B: 'not a simple LQR-like control strategy': the hip bends far
    more than the ankle, and the CoP is held at the toe (the clamp is used) without
    leaving the foot."""
    s = fig10["summary"]
    assert s["recovered"], s
    assert abs(s["hip_peak_rad"]) > 5 * abs(s["ankle_peak_rad"])  # 0.43 against 0.04 rad
    assert s["hip_peak_rad"] > 0  # the trunk pitches forward under a push from behind
    assert s["cop_max_m"] == pytest.approx(0.1, abs=1e-3)  # held at the toe, 1 mm slack
    assert s["cop_min_m"] > -0.1


def test_example_file_is_what_make_example_recording_writes(tmp_path):
    """The shipped data/human_example.csv is reproducible from its recipe."""
    made = human.make_example_recording(tmp_path / "again.csv")
    shipped = pd.read_csv(human.EXAMPLE_CSV, comment="#")
    # 1e-6: the file's 6 decimals; the simulation itself is deterministic
    np.testing.assert_allclose(shipped.to_numpy(), made.to_numpy(), atol=1e-6)
    header = human.EXAMPLE_CSV.read_text().splitlines()[:6]
    assert any("180 N for 0.12 s" in line for line in header)  # the truth, stated


def test_fit_recovers_the_push_the_example_was_made_with(fit):
    """Least squares with the noise the file was made with (0.003 rad, 0.002 m):
    the estimate is unbiased to first order with the reported standard errors, so
    the truth must lie within 4 of them (a 6e-5 chance of a false alarm per
    parameter); the standard errors themselves must be small (< 2 % of the truth),
    else the check would be vacuous."""
    f, _ = fit
    truth = human.EXAMPLE_TRUTH
    assert f.success
    assert abs(f.force_N - truth["force_N"]) < 4 * f.force_se_N
    assert abs(f.duration_s - truth["duration_s"]) < 4 * f.duration_se_s
    impulse = truth["force_N"] * truth["duration_s"]
    assert abs(f.impulse_Ns - impulse) < 4 * f.impulse_se_Ns
    assert f.force_se_N < 0.02 * truth["force_N"]
    assert f.duration_se_s < 0.02 * truth["duration_s"]
    assert f.impulse_se_Ns < 0.01 * impulse  # the product is far better determined


def test_fit_error_is_the_noise(fit):
    """At the optimum the residual is the added noise: rms per channel within 15 %
    of the standard deviation it was made with (301 samples: the rms of that many
    normal draws is within 15 % with probability > 0.99), reduced chi-square near 1
    (within 0.6-1.4: the noise weights are themselves estimates, +-10 % each)."""
    f, png = fit
    for name, sd in human.EXAMPLE_NOISE.items():
        assert f.rms[name] == pytest.approx(sd, rel=0.15), name
    assert 0.6 < f.reduced_chi2 < 1.4


def test_the_fit_plot_draws_each_channel_its_simulation_and_its_error(fit):
    """The PNG holds one column of panels per channel (three here: 12 x 5 inches) with
    the simulation's line (matplotlib's C0 blue) and the fit error's (C3 red)."""
    f, png = fit
    img = matplotlib.image.imread(png)[:, :, :3]
    h, w = img.shape[:2]
    assert w / h == pytest.approx(12 / 5, rel=0.02)  # rounding of the pixel sizes
    assert len(f.recording.channels) == 3
    for hex_colour in ("#1f77b4", "#d62728"):
        rgb = np.array(matplotlib.colors.to_rgb(hex_colour))
        near = np.abs(img - rgb).max(axis=2) < 0.02  # antialiasing blends edge pixels
        assert near.sum() > 1000, hex_colour  # lines, not a stray pixel


def test_noise_free_recording_is_fitted_exactly(tmp_path):
    """With (almost) no noise, a correct fit lands on the truth."""
    path = tmp_path / "clean.csv"
    tiny = {"ankle_rad": 1e-7, "hip_rad": 1e-7, "cop_m": 1e-7}
    human.make_example_recording(path, force_N=230.0, duration_s=0.08, noise=tiny)
    f = human.compare_human(path)
    # 1e-4 relative: the file's 6 decimals and 1 ms record interpolation limit it
    assert f.force_N == pytest.approx(230.0, rel=1e-4)
    assert f.duration_s == pytest.approx(0.08, rel=1e-4)


def test_noise_std_estimates_a_known_noise_level():
    """A smooth signal plus white noise of known std, 5000 samples: the MAD of the
    second differences has ~2 % relative error at this size, so 6 % is 3 sigma."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 3, 5000)
    y = 0.4 * np.sin(2 * math.pi * t) + rng.normal(0, 0.003, t.size)
    assert human.noise_std(y) == pytest.approx(0.003, rel=0.06)


def write(tmp_path, text, name="rec.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_recording_format(tmp_path):
    p = write(
        tmp_path,
        "# comment\nt_s,hip_rad,ankle_rad,extra\n-0.02,0.1,0.01,x\n-0.01,0.3,0.03,y\n"
        "0,0.2,0.02,z\n0.01,0.2,0.02,z\n0.02,0.2,0.02,z\n0.03,0.2,0.02,z\n",
    )
    rec = human.load_recording(p)
    assert list(rec.channels) == ["ankle_rad", "hip_rad"]  # no cop_m: optional
    np.testing.assert_array_equal(rec.t, [0, 0.01, 0.02, 0.03])  # t < 0 not fitted
    base = human.load_recording(p, baseline=True)
    np.testing.assert_allclose(base.channels["hip_rad"], 0.0, atol=1e-15)  # 0.2 - 0.2
    np.testing.assert_allclose(base.channels["ankle_rad"], 0.0, atol=1e-15)


@pytest.mark.parametrize(
    "text, match",
    [
        ("t_s,ankle_rad\n0,0\n1,0\n", r"missing column\(s\) \['hip_rad'\]"),
        ("t_s,ankle_rad,hip_rad\n0,0,0\n0,0,0\n1,0,0\n2,0,0\n", "increase"),
        ("t_s,ankle_rad,hip_rad\n0,0,0\n1,a,0\n2,0,0\n3,0,0\n", "row 2"),
        ("t_s,ankle_rad,hip_rad\n0,0,0\n1,0,0\n2,0,0\n3,0,0\n", None),
    ],
)
def test_bad_recordings_are_refused_with_the_reason(tmp_path, text, match):
    p = write(tmp_path, text)
    if match is None:  # valid, but baseline=True needs quiet stance before t = 0
        with pytest.raises(ValueError, match="t_s < 0"):
            human.load_recording(p, baseline=True)
    else:
        with pytest.raises(ValueError, match=match):
            human.load_recording(p)


def test_cli_parses_and_refuses_a_bad_recording_without_a_traceback(tmp_path, capsys):
    args = build_parser().parse_args(["compare-human", "rec.csv", "--out", "x.png", "--baseline"])
    assert (args.file, args.out, args.baseline) == ("rec.csv", "x.png", True)
    bad = write(tmp_path, "t_s,ankle_rad\n0,0\n1,0\n")
    assert main(["compare-human", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("balance-lab: error:") and "missing column(s) ['hip_rad']" in err
    assert "Traceback" not in err
