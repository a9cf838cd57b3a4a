"""Tests of the paper's data and its one reader (lab.core.paper, data/paper.toml).

Oracle: a second transcription of B. Stephens, "Integral Control of Humanoid Balance"
(IROS 2007), typed here from the paper independently of data/paper.toml: Fig. 4's
model, Section III's weights and K_LQR, Tables I-III, Section V's gains and the
impulses stated in Section III.A.  The defaults that quote the paper (the models'
and the controllers') are checked against the same literals.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import controllers
import lab
from lab.core.paper import paper_data, paper_max_impulse

# -- the paper, transcribed a second time ------------------------------------------
FIG4 = dict(m1_kg=35.0, m2_kg=35.0, L1_m=1.0, L2_m=1.0)  # Fig. 4 caption
Q_DIAG, R_DIAG = [1e4, 1e6, 1.0, 10.0], [100.0, 100.0]  # Section III
K_LQR = [[1383.0, 347.6, 508.2, 151.0], [299.2, 366.6, 131.6, 77.62]]  # Section III
TABLE_I = dict(k_CMp=400.0, k_CMd=50.0, k_CoP=100.0, K_tau_diag=[1e4, 1e4])
TABLE_II = dict(m1_kg=25.0, m2_kg=45.0, L1_m=0.9, L2_m=0.5, push_force_N=205.0,
                push_duration_s=0.1, k_CMp=100.0, k_CMd=5.0, k_CoP=100.0,
                K_tau_diag=[1e4, 1e4])  # fmt: skip
TABLE_III = dict(links=["tibia", "femur", "torso"], mass_kg=[10.4024, 11.352, 36.24],
                 length_m=[0.3810, 0.3918, 0.6320],
                 inertia_kgm2=[0.570853, 0.656981, 10.9458])  # fmt: skip
SECTION_V = dict(Kp_diag=[10.0] * 4, Kd_diag=[10.0] * 4, Ki=2.5)
STATED_NS = {"copr": 23.0, "clqr": 21.0}  # Section III.A: "23Ns ... opposed to the 21Ns"


@pytest.fixture(scope="module")
def data():
    return paper_data()


def test_the_data_is_the_papers_numbers(data):
    assert {k: data["fig4_model"][k] for k in FIG4} == FIG4
    assert data["fig4_model"]["com_frac"] == 0.5  # "the center of mass of each link is at
    # the center" (Section III)
    assert data["foot"]["foot_m"] == [-0.1, 0.1]  # Section III.A's CoP interval
    assert (data["lqr"]["Q_diag"], data["lqr"]["R_diag"]) == (Q_DIAG, R_DIAG)
    assert data["lqr"]["K_LQR"] == K_LQR
    assert {k: data["table_I"][k] for k in TABLE_I} == TABLE_I
    assert {k: data["table_II"][k] for k in TABLE_II} == TABLE_II
    assert {k: data["table_III"][k] for k in TABLE_III} == TABLE_III
    assert {k: data["tracking"][k] for k in SECTION_V} == SECTION_V
    assert (data["fig5"]["impulse_Ns"], data["fig9"]["impulse_Ns"]) == (23.0, 17.0)
    assert data["fig9"]["clqr_lookahead_s"] == 1.0  # Fig. 9 caption
    assert data["ordering"]["worst_to_best"] == ["lqr", "lqr_sat", "clqr", "copr"]
    src = data["source"]
    assert (src["author"], src["title"], src["year"]) == (
        "Benjamin Stephens", "Integral Control of Humanoid Balance", 2007)  # fmt: skip


def test_the_stated_impulses_and_the_unstated_ones(data):
    """Section III.A states two numbers; the two LQRs are bars without a number, and
    a controller the paper does not have has none either: NaN, each with its note."""
    for name, value in STATED_NS.items():
        assert paper_max_impulse(name, data) == (value, "stated in text, Section III.A")
    for name in ("lqr", "lqr_sat"):
        value, note = paper_max_impulse(name, data)
        assert math.isnan(value) and note == "bar chart only, no number published"
    for name in ("copr_hip", None):
        value, note = paper_max_impulse(name, data)
        assert math.isnan(value) and note == "not in the paper"


def test_every_reader_gets_a_fresh_copy():
    """A caller that edits what it got cannot change what the next one reads."""
    first = paper_data()
    first["lqr"]["K_LQR"][0][0] = -1.0
    first["table_I"].clear()
    again = paper_data()
    assert again["lqr"]["K_LQR"] == K_LQR and again["table_I"]["k_CMp"] == 400.0


def test_another_file_is_read_when_named(tmp_path):
    path = tmp_path / "other.toml"
    path.write_text('[max_impulse.lqr]\nvalue_Ns = 9.5\nnote = "a test"\n')
    assert paper_max_impulse("lqr", paper_data(path)) == (9.5, "a test")


def test_the_defaults_that_quote_the_paper_are_its_numbers():
    """Fig. 4's model, Table III's biped and Table I's / Section V's gains as the
    builders and the controllers give them by default."""
    dip = lab.double_pendulum()
    assert [(k.mass_kg, k.length_m, k.com_frac) for k in dip.params.links] == [
        (35.0, 1.0, 0.5), (35.0, 1.0, 0.5)]  # fmt: skip
    biped = lab.planar_biped()
    links = biped.params.links
    assert [k.mass_kg for k in links] == TABLE_III["mass_kg"]
    assert [k.length_m for k in links] == TABLE_III["length_m"]
    assert [k.inertia for k in links] == pytest.approx(TABLE_III["inertia_kgm2"], rel=1e-12)
    copr = controllers.make("copr", dip)
    assert (copr.k_CMp, copr.k_CMd, copr.k_CoP) == (400.0, 50.0, 100.0)
    np.testing.assert_array_equal(copr.K_tau, np.diag(TABLE_I["K_tau_diag"]))
    assert controllers.parameters("clqr")["horizon_s"] == 1.0  # Fig. 9's lookahead
    assert controllers.parameters("clqr")["foot_m"] == (-0.1, 0.1)
    tracking = controllers.parameters("tracking")
    assert tracking["Kp"] == tuple(SECTION_V["Kp_diag"])
    assert tracking["Kd"] == tuple(SECTION_V["Kd_diag"])
    assert tracking["Ki"] == SECTION_V["Ki"]
