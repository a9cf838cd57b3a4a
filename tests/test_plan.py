"""Plans (lab.engine.plan): a study's cases as plain descriptions.  Oracles: counting
(a grid has points x directions x magnitudes cases), and the rule that an ideal entry
is the very case of an ideal study (same description, same key)."""

from __future__ import annotations

import itertools

from lab.engine import plan
from lab.engine import study as S
from lab.engine.store import case_key


def grid(**disturbance):
    return S.from_dict(
        {
            "study": {"name": "g"},
            "disturbance": {"impulse_Ns": [5.0, 10.0], **disturbance},
            "controller": [{"name": "lqr"}],
        }
    )


def test_a_grid_has_one_case_per_point_direction_and_magnitude():
    st = grid(points=[[0, 1.0], [1, 0.5]], directions=[1, -1], impulse_Ns=[1.0, 2.0, 3.0])
    got = list(plan.iter_grid_disturbances(st))
    assert plan.grid_size(st) == len(got) == 2 * 2 * 3
    want = itertools.product([(0, 1.0), (1, 0.5)], [1, -1], [1.0, 2.0, 3.0])
    assert [(d["link"], d["at_frac"], d["impulse_Ns"]) for d in got] == [
        (link, at, sign * x) for (link, at), sign, x in want
    ]


def test_a_push_grid_is_every_force_and_duration_pair():
    st = S.from_dict(
        {
            "study": {"name": "p"},
            "disturbance": {"kind": "push", "force_N": [50.0, 100.0], "duration_s": [0.1, 0.2]},
            "controller": [{"name": "lqr"}],
        }
    )
    got = [(d["force_N"], d["duration_s"]) for d in plan.iter_grid_disturbances(st)]
    assert got == [(50.0, 0.1), (50.0, 0.2), (100.0, 0.1), (100.0, 0.2)]
    assert plan.grid_size(st) == 4


def test_grid_descs_add_each_disturbance_to_the_base():
    st = grid()
    base = plan.base_desc(st, st.controllers[0], "fp")
    descs = list(plan.grid_descs(base, st))
    assert [d["disturbance"]["impulse_Ns"] for d in descs] == [5.0, 10.0]
    assert all({k: v for k, v in d.items() if k != "disturbance"} == base for d in descs)


def test_an_ideal_imperfection_is_the_ideal_case():
    st = S.from_dict(
        {
            "study": {"name": "i"},
            "disturbance": {"impulse_Ns": [5.0]},
            "controller": [{"name": "lqr"}],
            "imperfection": [
                {"name": "ideal"},
                {"name": "noisy", "sensing": {"noise_q_rad": 0.01}},
            ],
        }
    )
    c = st.controllers[0]
    ideal, noisy = st.imperfections
    plain = plan.base_desc(st, c, "fp")
    assert case_key(plan.base_desc(st, c, "fp", ideal)) == case_key(plain)
    assert case_key(plan.base_desc(st, c, "fp", noisy)) != case_key(plain)
    assert plan.base_desc(st, c, "fp", noisy)["sensing"]["noise_q_rad"] == 0.01


def test_the_fingerprint_and_the_engine_are_part_of_the_case():
    st = grid()
    c = st.controllers[0]
    a, b = plan.base_desc(st, c, "one"), plan.base_desc(st, c, "two")
    assert case_key(a) != case_key(b)
    assert a["simulation"]["engine"] == "lab"
    assert a["simulation"]["criterion"] == "rule"  # the paper's foot rule judges the trial
    assert "timing" not in a  # the ideal latency is the ideal case


def test_model_label_names_the_parameters():
    assert plan.model_label(S.ModelSpec("double_pendulum")) == "double_pendulum"
    spec = S.ModelSpec("double_pendulum", (("m1", 30.0),))
    assert plan.model_label(spec) == "double_pendulum(m1=30.0)"
