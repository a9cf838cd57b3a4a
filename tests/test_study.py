"""Study files: loading, validation errors that name the key and the file, and the
paper's data as transcribed in data/paper.toml."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import controllers
from lab.core.models import double_pendulum
from lab.core.paper import paper_data, paper_max_impulse
from lab.engine import study as S

MINIMAL = """
[disturbance]
impulse_Ns = [5.0]

[[controller]]
name = "lqr"
"""


def write(tmp_path, text: str, name: str = "s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def load_text(tmp_path, text: str):
    return S.load(write(tmp_path, text))


# --- the shipped studies ------------------------------------------------------------


@pytest.mark.parametrize("name", S.available())
def test_every_shipped_study_loads_and_is_json(name):
    st = S.load(name)
    assert st.name == name
    json.dumps(st.as_dict())  # the manifest stores it


def test_the_paper_studies_the_sweep_and_the_readings_are_shipped():
    assert {"paper-fig5", "paper-fig6", "paper-fig9", "impulse-sweep", "readings"} <= set(
        S.available()
    )


def test_paper_fig6_is_the_papers_comparison():
    st = S.load("paper-fig6")
    assert st.kind == "search"
    names = [c.name for c in st.controllers]
    assert names[:4] == ["lqr", "lqr_sat", "clqr", "copr"]  # Fig. 6's four, in its order
    assert names[4:] == ["copr_hip"]  # the hip variant, beyond the paper
    assert all(c.paper is None for c in st.controllers[4:])  # no paper number to show
    assert st.search.resolution_Ns == 0.1
    assert dict(st.failure)["foot_m"] == (-0.1, 0.1)
    assert st.model.builder == "double_pendulum"
    assert S.params_dict(st.model.params) == {"m1": 35.0, "m2": 35.0, "L1": 1.0, "L2": 1.0}
    assert st.disturbance.link == -1 and st.disturbance.at_frac == 0.5
    assert st.bound.enabled
    assert st.simulation.t_final_s == S.STANDARD_T_FINAL_S


def test_readings_ablates_copr_readings_and_the_clqr_horizon():
    st = S.load("readings")
    copr = [c for c in st.controllers if c.name == "copr"]
    clqr = [c for c in st.controllers if c.name == "clqr"]
    readings = {(dict(c.params)["cm_reading"], dict(c.params)["cop_star"]) for c in copr}
    assert readings == {
        (cm, cs)
        for cm in ("least_norm", "printed")
        for cs in ("keep_sign", "raw", "current_normal")
    }
    horizons = sorted(dict(c.params)["horizon_s"] for c in clqr)
    assert horizons[0] == 0.3 and horizons[-1] == 2.0 and 1.0 in horizons


def test_impulse_sweep_grid_is_0_to_30_in_1Ns_steps():
    st = S.load("impulse-sweep")
    assert st.disturbance.impulse_Ns == tuple(float(i) for i in range(31))


# --- validation ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, key",
    [
        ("colour = 'red'\n" + MINIMAL, "colour"),
        (
            "[search]\nresolutoin_Ns = 0.1\n" + MINIMAL.replace("impulse_Ns = [5.0]", ""),
            "resolutoin_Ns",
        ),
        (MINIMAL + "params = {}\ngains = 3\n", "gains"),
        ("[simulation]\ndt = 1e-4\n" + MINIMAL, "dt"),
        ("[failure]\nfoot = [-0.1, 0.1]\n" + MINIMAL, "foot"),
        ("[output]\nplot = ['bars']\n" + MINIMAL, "plot"),
    ],
)
def test_unknown_keys_are_errors_naming_key_and_file(tmp_path, text, key):
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text)
    assert key in str(err.value)
    assert "s.toml" in str(err.value)


@pytest.mark.parametrize(
    "text, key",
    [
        ("[search]\nresolution_Ns = -0.1\n[[controller]]\nname = 'lqr'\n", "resolution_Ns"),
        ("[search]\nprobes = 1\n[[controller]]\nname = 'lqr'\n", "probes"),
        ("[search]\nlow_Ns = 0.05\n[[controller]]\nname = 'lqr'\n", "low_Ns"),
        (
            "[disturbance]\nat_frac = 2.0\nimpulse_Ns = [1.0]\n[[controller]]\nname = 'lqr'\n",
            "at_frac",
        ),
        ("[disturbance]\nimpulse_Ns = 'many'\n[[controller]]\nname = 'lqr'\n", "impulse_Ns"),
        (
            "[disturbance]\nimpulse_Ns = {start = 0.0, stop = 1.05, step = 0.1}\n"
            "[[controller]]\nname = 'lqr'\n",
            "impulse_Ns",
        ),
        ("[failure]\nfoot_m = [0.1, -0.1]\n" + MINIMAL, "foot_m"),
        ("[failure]\nrest_angle_rad = -1.0\n" + MINIMAL, "rest_angle_rad"),
        ("[model]\nbuilder = 'triple'\n" + MINIMAL, "builder"),
        ("[model]\nparams = { m3 = 1.0 }\n" + MINIMAL, "m3"),
        ("[model]\nparams = { m1 = -35.0 }\n" + MINIMAL, "mass_kg"),
        ("[simulation]\nt_final_s = 2.0\n" + MINIMAL, "t_final_s"),
        ("[simulation]\ndt_s = 3e-4\n" + MINIMAL, "t_final_s"),
        ("[disturbance]\nimpulse_Ns = [5.0]\n", "[[controller]]"),
        (MINIMAL + "[[controller]]\nname = 'lqr'\n", "twice"),
        ("[output]\nplots = ['bars']\n" + MINIMAL, "plots"),
        ("[output]\nplots = ['response']\n" + MINIMAL, "plots"),
        (MINIMAL + "paper = 'nobody'\n", "paper"),
    ],
)
def test_bad_values_are_errors_naming_key_and_file(tmp_path, text, key):
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text)
    assert key in str(err.value)
    assert "s.toml" in str(err.value)


def test_shorter_trials_need_a_stated_reason(tmp_path):
    # A shorter t_final changes what counts as a failure (back at rest by t_final),
    # so it is only allowed with a note saying why.
    st = load_text(
        tmp_path, "[simulation]\nt_final_s = 2.0\nnote = 'a quick look only'\n" + MINIMAL
    )
    assert st.simulation.t_final_s == 2.0 and st.simulation.note


def test_grid_and_sweep_expand(tmp_path):
    st = load_text(
        tmp_path,
        """
[disturbance]
impulse_Ns = { start = 0.0, stop = 3.0, step = 0.5 }
[[controller]]
name = "copr"
params = { k_CoP = 100.0 }
sweep = { cm_reading = ["least_norm", "printed"] }
""",
    )
    assert st.disturbance.impulse_Ns == (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
    assert [c.variant for c in st.controllers] == [
        "k_CoP=100.0,cm_reading=least_norm",
        "k_CoP=100.0,cm_reading=printed",
    ]
    assert all(dict(c.params)["k_CoP"] == 100.0 for c in st.controllers)


def test_unknown_study_name_lists_the_available_ones():
    with pytest.raises(ValueError, match="paper-fig6"):
        S.load("no-such-study")


# --- checks that need the registry --------------------------------------------------


def test_missing_controller_is_a_clear_error(tmp_path):
    st = load_text(tmp_path, MINIMAL.replace("'lqr'", "'x'").replace('"lqr"', '"not_yet"'))
    with pytest.raises(ValueError) as err:
        S.check_runnable(st)
    assert "not_yet" in str(err.value) and "not registered" in str(err.value)


def test_paper_studies_fail_clearly_before_clqr_exists(monkeypatch):
    # Whether or not clqr is registered today, a paper study that names it must say
    # so when it is not (the registry without it is what the lab had before clqr).
    monkeypatch.delitem(controllers.registry._REGISTRY, "clqr", raising=False)
    for name in ("paper-fig6", "paper-fig9"):
        with pytest.raises(ValueError) as err:
            S.check_runnable(S.load(name))
        assert "clqr" in str(err.value) and "not registered" in str(err.value)
        assert name in str(err.value)


def test_unknown_and_bad_controller_parameters_name_the_key(tmp_path):
    st = load_text(tmp_path, MINIMAL + "params = { gain = 1.0 }\n")
    with pytest.raises(ValueError, match=r"s\.toml.*gain"):
        S.check_runnable(st)
    st = load_text(tmp_path, MINIMAL.replace('"lqr"', '"copr"') + "params = { cm_reading = 'x' }\n")
    with pytest.raises(ValueError, match=r"s\.toml.*cm_reading"):
        S.check_runnable(st)


def test_the_study_foot_reaches_controllers_that_take_one(tmp_path):
    st = load_text(
        tmp_path, "[failure]\nfoot_m = [-0.05, 0.12]\n" + MINIMAL.replace('"lqr"', '"lqr_sat"')
    )
    assert S.resolved_controller_params(st, st.controllers[0])["foot_m"] == [-0.05, 0.12]


# --- the paper's data -----------------------------------------------------------------


def test_paper_numbers():
    d = paper_data()
    assert paper_max_impulse("copr", d) == (23.0, "stated in text, Section III.A")
    assert paper_max_impulse("clqr", d)[0] == 21.0
    for name in ("lqr", "lqr_sat"):
        value, note = paper_max_impulse(name, d)
        assert np.isnan(value) and note == "bar chart only, no number published"
    assert d["foot"]["foot_m"] == [-0.1, 0.1]
    assert d["table_I"]["k_CMp"] == 400.0 and d["table_I"]["K_tau_diag"] == [1e4, 1e4]


def test_paper_K_LQR_matches_the_gain_from_its_Q_and_R():
    # Independent check of the transcription: python-control's LQR on the Fig. 4 model
    # with the paper's Q and R.  0.1 %: the paper prints 4-5 significant digits
    # (77.62 is rounded to 0.065 %).
    from controllers.lqr import lqr_gain

    d = paper_data()
    m = d["fig4_model"]
    model = double_pendulum(m["m1_kg"], m["m2_kg"], m["L1_m"], m["L2_m"])
    K = lqr_gain(model, d["lqr"]["Q_diag"], d["lqr"]["R_diag"])
    np.testing.assert_allclose(K, np.array(d["lqr"]["K_LQR"]), rtol=1e-3)


def test_defaults_are_written_out_so_equal_controllers_are_one_case(tmp_path):
    a = load_text(tmp_path, MINIMAL.replace('"lqr"', '"copr"'))
    b = load_text(
        tmp_path,
        MINIMAL.replace('"lqr"', '"copr"')
        + "params = { cm_reading = 'least_norm', k_CoP = 100 }\n",
    )
    pa = S.resolved_controller_params(a, a.controllers[0])
    pb = S.resolved_controller_params(b, b.controllers[0])
    assert pa == pb
    assert pa["k_CoP"] == 100.0 and isinstance(pb["k_CoP"], float)
    assert pa["foot_m"] == [-0.1, 0.1]


def test_the_papers_impulses_attach_only_to_the_fig4_model():
    """Section III.A's 23 and 21 N s are for the Fig. 4 model; the Table II model of
    paper-fig10 must not carry them."""
    fig10 = S.load("paper-fig10")
    assert all(c.paper is None for c in fig10.controllers)
    assert math.isnan(paper_max_impulse(None)[0])
    fig6 = S.load("paper-fig6")
    assert {c.name: c.paper for c in fig6.controllers}["copr"] == "copr"


def test_animation_output_needs_a_grid_study():
    data = {
        "disturbance": {"kind": "impulse"},
        "search": {},
        "controller": [{"name": "copr"}],
        "output": {"plots": ["animation"]},
    }
    with pytest.raises(ValueError, match="'animation' needs a grid study"):
        S.from_dict(data, file="a.toml")
    assert "animation" in S.load("paper-fig9").output.plots


# --- every mistake at once -----------------------------------------------------------


def test_every_mistake_is_listed_at_once_one_line_each(tmp_path):
    # Five independent mistakes in five sections: one message, one line per mistake,
    # each line naming the file and its key, so the file is fixed in one pass.
    text = """
colour = "red"
[simulation]
dt_s = -1e-4
[failure]
rest_angle_rad = "small"
[disturbance]
at_frac = 2.0
impulse_Ns = [5.0]
[output]
plots = ["pie"]
[[controller]]
name = "lqr"
"""
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text)
    lines = str(err.value).splitlines()
    keys = ["colour", "dt_s", "rest_angle_rad", "at_frac", "plots"]
    assert len(lines) == 1 + len(keys)  # a header, then one line per mistake
    assert "5 mistakes" in lines[0]
    for key in keys:
        (line,) = [line for line in lines[1:] if key in line]  # exactly one line each
        assert "s.toml" in line


def test_a_single_mistake_is_one_line(tmp_path):
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, "[simulation]\ndt_s = 'fine'\n" + MINIMAL)
    assert len(str(err.value).splitlines()) == 1
    assert "dt_s" in str(err.value) and "s.toml" in str(err.value)


def test_two_bad_controllers_are_both_reported(tmp_path):
    st = load_text(
        tmp_path,
        MINIMAL
        + "params = { gain = 1.0 }\n"
        + "[[controller]]\nname = 'copr'\nparams = { cm_reading = 'x' }\n",
    )
    with pytest.raises(ValueError) as err:
        S.check_runnable(st)
    lines = str(err.value).splitlines()
    assert len(lines) == 3 and "gain" in lines[1] and "cm_reading" in lines[2]


def test_a_mistake_in_a_controller_entry_does_not_hide_the_next(tmp_path):
    text = MINIMAL + "gains = 3\n[[controller]]\nname = 'copr'\nsweep = { k_CoP = [] }\n"
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text)
    assert "gains" in str(err.value) and "sweep.k_CoP" in str(err.value)


def test_a_grid_too_long_is_refused_not_expanded(tmp_path):
    text = MINIMAL.replace("[5.0]", "{ start = 0.0, stop = 1e6, step = 1e-3 }")
    with pytest.raises(ValueError, match=r"s\.toml.*impulse_Ns.*at most"):
        load_text(tmp_path, text)


# --- one load: the schema's and the controllers' mistakes together --------------------


def test_a_schema_mistake_and_a_controller_mistake_are_named_in_one_run(tmp_path):
    # A negative step, a misspelt disturbance kind and a gain given as a string: three
    # mistakes of two kinds (the schema's, a controller's), one ValueError naming each
    # with its file, key and value.
    text = """
[simulation]
dt_s = -1e-4
[disturbance]
kind = "impluse"
impulse_Ns = [5.0]
[[controller]]
name = "copr"
params = { k_CoP = "high" }
"""
    with pytest.raises(ValueError) as err:
        S.load(write(tmp_path, text), runnable=True)
    lines = str(err.value).splitlines()
    assert "3 mistakes" in lines[0] and len(lines) == 4
    for key, value in (("dt_s", "-0.0001"), ("kind", "'impluse'"), ("k_CoP", "'high'")):
        (line,) = [line for line in lines[1:] if key in line]
        assert "s.toml" in line and value in line and "allowed" in line


def test_controller_names_are_checked_even_when_the_model_is_wrong(tmp_path):
    text = "[model]\nparams = { m1 = -35.0 }\n" + MINIMAL + "params = { gain = 1.0 }\n"
    with pytest.raises(ValueError) as err:
        S.load(write(tmp_path, text), runnable=True)
    assert "mass_kg" in str(err.value) and "params.gain" in str(err.value)


def test_a_study_loaded_runnable_does_not_build_its_controllers_again(tmp_path, monkeypatch):
    built = []
    make = controllers.make

    def counting(name, model, **params):
        built.append(name)
        return make(name, model, **params)

    monkeypatch.setattr(controllers, "make", counting)
    text = MINIMAL + "[[controller]]\nname = 'copr'\n"
    st = S.load(write(tmp_path, text), runnable=True)
    assert built == ["lqr", "copr"]  # once each, by the load
    kinds = S.check_runnable(st)
    assert built == ["lqr", "copr"]  # not again
    assert kinds == {("lqr", "default"): "continuous", ("copr", "default"): "continuous"}


# --- the engine, the criterion and the contact ----------------------------------------


def test_the_engine_and_the_criterion_default_to_the_lab_and_the_rule(tmp_path):
    st = load_text(tmp_path, MINIMAL)
    assert st.simulation.engine == "lab" and st.simulation.criterion == "rule"
    assert st.contact is None  # the lab's engine has no foot body
    assert st.as_dict()["simulation"]["engine"] == "lab"


MUJOCO = "[simulation]\nengine = 'mujoco'\n"


@pytest.mark.parametrize(
    "text, key, value",
    [
        ("[simulation]\nengine = 'bullet'\n", "engine", "'bullet'"),
        ("[simulation]\ncriterion = 'physics'\n", "criterion", "'physics'"),
        ("[simulation]\ncriterion = 'feel'\nengine = 'mujoco'\n", "criterion", "'feel'"),
        (MUJOCO + "[contact]\nfoot_mass_kg = -1.0\n", "foot_mass_kg", "-1.0"),
        (MUJOCO + "[contact]\nfriction = 'grippy'\n", "friction", "grippy"),
        (MUJOCO + "[contact]\nfoot_mass = 1.0\n", "foot_mass", "unknown"),
        # 0.1 ms steps: a contact time constant of 0.15 ms is below two of them
        (MUJOCO + "[contact]\ntimeconst_s = 1.5e-4\n", "timeconst_s", "0.00015"),
        ("[contact]\nfriction = 0.5\n", "[contact]", "engine = 'lab'"),
    ],
)
def test_engine_criterion_and_contact_mistakes_name_the_key(tmp_path, text, key, value):
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text + MINIMAL)
    assert key in str(err.value) and value in str(err.value) and "s.toml" in str(err.value)


def test_every_bad_contact_field_is_named_at_once(tmp_path):
    text = MUJOCO + "[contact]\nfoot_mass_kg = -1.0\nfriction = 0.0\n"
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text + MINIMAL)
    assert "2 mistakes" in str(err.value)
    assert "foot_mass_kg" in str(err.value) and "friction" in str(err.value)


def test_the_mujoco_engine_gets_a_contact_with_every_default_written_out(tmp_path):
    from lab.core.contact import Contact

    st = load_text(tmp_path, MUJOCO + MINIMAL)
    assert S.params_dict(st.contact) == Contact().as_dict()
    st = load_text(
        tmp_path,
        "[simulation]\nengine = 'mujoco'\ncriterion = 'physics'\n[contact]\nfriction = 1\n"
        + MINIMAL,
    )
    assert st.simulation.criterion == "physics"
    contact = S.params_dict(st.contact)
    assert contact["friction"] == 1.0 and isinstance(contact["friction"], float)
    assert contact == {**Contact().as_dict(), "friction": 1.0}
    assert st.as_dict()["contact"] == contact


# --- delay_periods from the declared latency -----------------------------------------

NMPC_RT = """
[disturbance]
impulse_Ns = [5.0]
[[controller]]
name = "nmpc_rt"
"""


@pytest.mark.parametrize(
    "timing, params, expected",
    [
        ("", "", 0),  # no latency declared: the controller's default, no compensation
        ("[timing]\nlatency = 'ideal'\n", "", 0),
        ("[timing]\nlatency = 'one_period'\n", "", 1),
        # nmpc_rt's period is 5 ms: 12 ms is 2.4 periods, 13 ms 2.6, 12.5 ms 2.5 (up)
        ("[timing]\nlatency = 0.012\n", "", 2),
        ("[timing]\nlatency = 0.013\n", "", 3),
        ("[timing]\nlatency = 0.0125\n", "", 3),
        ("[timing]\nlatency = 0.012\n", "params = { period_s = 0.004 }\n", 3),
        ("[timing]\nlatency = 'one_period'\n", "params = { delay_periods = 0 }\n", 0),  # the user's
    ],
)
def test_a_declared_latency_sets_delay_periods_unless_the_user_does(
    tmp_path, timing, params, expected
):
    st = load_text(tmp_path, timing + NMPC_RT + params)
    assert S.resolved_controller_params(st, st.controllers[0])["delay_periods"] == expected


def test_realtime_fig6_sets_the_delay_its_latency_would_give():
    # realtime-fig6 writes delay_periods = 1 for nmpc_rt; its one-period latency gives
    # the same by default, so its table does not depend on which of the two sets it.
    st = S.load("realtime-fig6")
    (c,) = [c for c in st.controllers if c.name == "nmpc_rt"]
    assert dict(c.params)["delay_periods"] == 1
    params = tuple(p for p in c.params if p[0] != "delay_periods")
    bare = S.ControllerSpec(c.name, c.variant, params)
    assert S.latency_delay_periods(st, bare) == 1
    assert all(
        S.latency_delay_periods(st, other) is None for other in st.controllers if other is not c
    )


def test_a_mistake_in_an_imperfection_does_not_hide_the_next(tmp_path):
    text = MINIMAL + (
        "[[imperfection]]\nname = 'late'\nsensing = { delay_s = -1.0 }\n"
        "[[imperfection]]\nseeds = [1]\n"
        "[[imperfection]]\nname = 'heavy'\nplant = { mas = 0.1 }\n"
    )
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text)
    lines = str(err.value).splitlines()
    assert "3 mistakes" in lines[0]
    for key in ("delay_s", "#2 name", "mas"):
        (line,) = [line for line in lines[1:] if key in line]
        assert "s.toml" in line
