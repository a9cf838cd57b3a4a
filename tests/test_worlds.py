"""A study in several worlds (``[[world]]``): every controller searched under each
engine and criterion, the world in the variant, the case description and the table;
and the push as a declared force pulse (``[disturbance] pulse_s``).

Oracles: the schema as docs/study-schema.md states it, the case descriptions the
engine is documented to receive, and, for the physics verdict, a trial that the rule
stops early, which no verdict may call a recovery."""

from __future__ import annotations

import numpy as np
import pytest

import controllers
import lab
from lab.core.contact import Contact
from lab.engine import study as S
from lab.engine.plan import base_desc, dist_desc
from lab.engine.table import static_columns

WORLDS = """
[[world]]
engine = "lab"
criterion = "rule"

[[world]]
engine = "mujoco"
criterion = "rule"

[[world]]
engine = "mujoco"
criterion = "physics"
"""

STUDY = """
[simulation]
dt_s = 2e-4

[disturbance]
impulse_Ns = [5.0]
pulse_s = 0.005

[[controller]]
name = "lqr"

[[controller]]
name = "clqr"
variant = "lookahead 1.0 s"
params = { horizon_s = 1.0 }
""" + WORLDS


def load(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return S.load(p)


def test_each_controller_runs_in_each_world(tmp_path):
    st = load(tmp_path, STUDY)
    got = [(c.name, c.variant, st.world(c).engine, st.world(c).criterion) for c in st.controllers]
    assert got == [
        ("lqr", "lab rule", "lab", "rule"),
        ("lqr", "mujoco rule", "mujoco", "rule"),
        ("lqr", "mujoco physics", "mujoco", "physics"),
        ("clqr", "lookahead 1.0 s, lab rule", "lab", "rule"),
        ("clqr", "lookahead 1.0 s, mujoco rule", "mujoco", "rule"),
        ("clqr", "lookahead 1.0 s, mujoco physics", "mujoco", "physics"),
    ]
    assert st.engines == {"lab", "mujoco"}


def test_the_case_carries_its_world_and_a_foot_only_where_there_is_one(tmp_path):
    st = load(tmp_path, STUDY)
    descs = [base_desc(st, c, "code") for c in st.controllers[:3]]
    assert [(d["simulation"]["engine"], d["simulation"]["criterion"]) for d in descs] == [
        ("lab", "rule"), ("mujoco", "rule"), ("mujoco", "physics")]  # fmt: skip
    assert ["contact" in d for d in descs] == [False, True, True]
    assert descs[1]["contact"] == Contact().as_dict()  # the defaults, written out
    # three worlds, three cases: the keys differ
    assert len({str(d) for d in descs}) == 3


def test_the_table_names_the_world_of_each_row(tmp_path):
    st = load(tmp_path, STUDY)
    cols = [static_columns(st, c, {})[0] for c in st.controllers]
    assert [(c["engine"], c["criterion"]) for c in cols[:3]] == [
        ("lab", "rule"), ("mujoco", "rule"), ("mujoco", "physics")]  # fmt: skip
    one = load(tmp_path, STUDY.replace(WORLDS, ""))
    assert "engine" not in static_columns(one, one.controllers[0], {})[0]  # as before worlds


def test_the_pulse_reaches_the_case(tmp_path):
    st = load(tmp_path, STUDY)
    assert dist_desc(st, impulse_Ns=5.0)["pulse_s"] == 0.005
    plain = load(tmp_path, STUDY.replace("pulse_s = 0.005\n", ""))
    assert "pulse_s" not in dist_desc(plain, impulse_Ns=5.0)  # the instantaneous impulse


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda s: s.replace('"lab"\ncriterion = "rule"', '"lab"\ncriterion = "physics"'),
         "criterion"),
        (lambda s: s + '\n[[world]]\nengine = "mujoco"\ncriterion = "rule"\n', "declared twice"),
        (lambda s: s.replace("[simulation]\n", '[simulation]\nengine = "mujoco"\n'), "world"),
        (lambda s: s.replace('engine = "mujoco"\ncriterion = "rule"', 'engine = "mujocoo"'),
         "mujocoo"),
        (lambda s: s.replace('engine = "mujoco"\ncriterion = "rule"', 'engine = "mujoco"\nfoo = 1'),
         "foo"),
        (lambda s: s.replace("pulse_s = 0.005", "pulse_s = -1.0"), "pulse_s"),
    ],
)  # fmt: skip
def test_a_bad_world_or_pulse_names_the_key(tmp_path, edit, key):
    with pytest.raises(ValueError, match=key):
        load(tmp_path, edit(STUDY))


def test_contact_needs_a_world_with_a_foot(tmp_path):
    lab_only = STUDY.replace(WORLDS, '[[world]]\nengine = "lab"\n') + "\n[contact]\nfriction = 1\n"
    with pytest.raises(ValueError, match="contact"):
        load(tmp_path, lab_only)


def test_a_trial_stopped_by_the_rule_is_never_a_physical_recovery():
    """clqr at 12 N s breaks the rule in MuJoCo (its CoP reaches the toe at about 8 N s);
    stopped there, the rest of the trial was not seen: the physics verdict may not say
    'recovered'."""
    m = lab.double_pendulum()
    ctrl = controllers.make("clqr", m, horizon_s=1.0)
    tr = lab.simulate(m, ctrl, lab.Impulse(12.0, pulse_s=0.005), engine="mujoco", dt=2e-4,
                      t_final=1.0, stop_on_failure=True)  # fmt: skip
    assert tr.failure is not None
    assert tr.meta["physics"]["failure"] is not None
    assert np.isnan(tr.q[-1]).all()  # the rest was not simulated
