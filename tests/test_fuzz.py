"""Generated bad input (Hypothesis): studies, ``controllers.make`` parameters of every
registered controller, ``lab.simulate`` arguments and ``compare-human`` recordings.

The property, for every input: either a valid result, or a ``ValueError`` whose
message names the key (parameter, column) that is wrong, and the file when there is
one.  Never another exception, never a hang.  The oracle is the mutation itself: the
test knows which keys it broke, so it knows what the message must name.

``make test`` runs a few hundred examples (derandomized, so a run is repeatable);
``make fuzz`` runs the ``fuzz`` profile (``HYPOTHESIS_PROFILE=fuzz``), twenty times
as many, with fresh random draws.
"""

from __future__ import annotations

import copy
import math
import os
import string

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import controllers
import lab
from lab.analysis.human import load_recording
from lab.engine import study as S

_QUIET = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
# deadline None: the first example of a test builds CasADi functions (~0.5 s)
settings.register_profile("lab-test", deadline=None, derandomize=True, suppress_health_check=_QUIET)
settings.register_profile("fuzz", deadline=None, derandomize=False, suppress_health_check=_QUIET)
PROFILE = "fuzz" if os.environ.get("HYPOTHESIS_PROFILE") == "fuzz" else "lab-test"
settings.load_profile(PROFILE)
SCALE = 20 if PROFILE == "fuzz" else 1


def examples(n: int):
    return settings(max_examples=n * SCALE)


FILE = "fz.toml"

# --- bad values -----------------------------------------------------------------------

NUMBERS = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 1e-300, 1e300, -1e300]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**20), max_value=10**20),
)
SCALARS = st.one_of(
    NUMBERS,
    st.booleans(),
    st.text(max_size=8),
    st.none(),
)
VALUES = st.one_of(
    SCALARS,
    st.lists(NUMBERS, max_size=6),
    st.lists(SCALARS, max_size=4),
    st.dictionaries(st.text(string.ascii_lowercase, min_size=1, max_size=6), SCALARS, max_size=3),
    st.builds(
        lambda a, b, c: {"start": a, "stop": b, "step": c}, NUMBERS, NUMBERS, NUMBERS
    ),  # a grid, often empty, inverted or enormous
    st.just([1.0] * 200_000),  # a huge list
)


# --- studies --------------------------------------------------------------------------

BASE = {"disturbance": {"impulse_Ns": [5.0]}, "controller": [{"name": "lqr"}]}

# (section, key) of the schema; "controller" is the first [[controller]] entry.
SCHEMA = {
    "study": ["name", "title", "description"],
    "model": ["builder", "params", "params.m1", "params.L2", "params.c1", "params.I2"],
    "simulation": ["t_final_s", "dt_s", "record_dt_s", "note"],
    "failure": [
        "foot_m",
        "cop_tol_m",
        "min_normal_N",
        "max_joint_rad",
        "torso_above_horizontal",
        "rest_angle_rad",
        "rest_rate_rads",
        "friction",
    ],
    "disturbance": [
        "kind",
        "link",
        "at_frac",
        "t_s",
        "impulse_Ns",
        "force_N",
        "duration_s",
        "points",
        "directions",
    ],
    "search": ["low_Ns", "high_Ns", "resolution_Ns", "probes"],
    "bound": ["enabled", "params"],
    "output": ["trajectories", "trajectory_dt_s", "latex", "plots"],
    "controller": ["name", "variant", "params", "paper", "sweep", "params.Q", "params.R"],
    "sensing": ["noise_rad", "delay_s"],
    "imperfection": ["name", "seeds"],
}
# Sections whose plain values the study keeps as given (for the "not silently wrong"
# check): a value that loads must be the value in the study, not a default.
KEPT = {"simulation": "simulation", "search": "search", "output": "output"}


def _set(data: dict, section: str, key: str, value) -> None:
    if section in ("controller", "imperfection"):
        entries = data.setdefault(section, [{"name": "a"}])
        if not (isinstance(entries, list) and entries and isinstance(entries[0], dict)):
            return  # the section itself was replaced by a bad value
        table = entries[0]
    else:
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            return
    *parents, last = key.split(".")
    for p in parents:
        if not isinstance(table.get(p), dict):
            table[p] = {}
        table = table[p]
    table[last] = value
    if section == "search" and isinstance(data.get("disturbance"), dict):
        data["disturbance"].pop("impulse_Ns", None)  # a search study has no impulse list


MUTATION = st.one_of(
    st.sampled_from([(s, k) for s, keys in SCHEMA.items() for k in keys]).flatmap(
        lambda sk: st.tuples(st.just(sk[0]), st.just(sk[1]), VALUES)
    ),
    # an unknown key, anywhere
    st.tuples(st.sampled_from(list(SCHEMA)), st.just("colour_of_the_sky"), SCALARS),
    # a whole section that is not a table
    st.tuples(st.sampled_from(["", "top"]), st.sampled_from(list(SCHEMA)), SCALARS),
)


@examples(150)
@given(st.lists(MUTATION, min_size=1, max_size=3))
def test_a_mutated_study_loads_or_names_the_key_and_file(mutations):
    data = copy.deepcopy(BASE)
    for section, key, value in mutations:
        if section in ("", "top"):
            data[key] = value
        else:
            _set(data, section, key, value)
    try:
        study = S.from_dict(data, file=FILE)
    except ValueError as err:
        msg = str(err)
        lines = msg.splitlines()
        body = lines[1:] if len(lines) > 1 else lines
        assert all(FILE in line for line in body), msg  # every line names the file
        names = {part for s, k, _ in mutations for part in (s, *k.split("."))} - {"", "top"}
        assert any(n in msg for n in names), (msg, mutations)  # and a key it broke
        return
    # loaded: the values given are the values kept (nothing silently replaced); a key
    # mutated twice keeps its last value
    last = {(section, key): value for section, key, value in mutations}
    for (section, key), value in last.items():
        if section in KEPT and "." not in key and isinstance(value, (int, float)):
            if not isinstance(value, bool) and isinstance(data.get(section), dict):
                kept = getattr(getattr(study, KEPT[section]), key)
                assert kept == value, (section, key, kept, value)
    try:
        S.check_runnable(study)
    except ValueError as err:
        assert FILE in str(err)


# --- controllers.make -----------------------------------------------------------------

_MODELS: dict[str, object] = {}


def _model(name: str):
    if name not in _MODELS:
        _MODELS[name] = controllers.default_model(name)
    return _MODELS[name]


MATRICES = st.one_of(
    st.lists(NUMBERS, min_size=1, max_size=5),
    st.lists(st.lists(NUMBERS, min_size=1, max_size=4), min_size=1, max_size=4),
)


@st.composite
def controller_mutation(draw):
    name = draw(st.sampled_from(controllers.available()))
    params = list(controllers.parameters(name))
    keys = draw(st.lists(st.sampled_from(params + ["gainz"]), min_size=1, max_size=2, unique=True))
    values = {k: draw(st.one_of(VALUES, MATRICES)) for k in keys}
    return name, values


@examples(150)
@given(controller_mutation())
def test_controller_parameters_make_a_controller_or_name_the_parameter(mutation):
    name, params = mutation
    try:
        ctrl = controllers.make(name, _model(name), **params)
    except ValueError as err:
        assert any(k in str(err) for k in params), (str(err), params)
        return
    assert getattr(ctrl, "kind", None) in ("continuous", "sampled")


# --- lab.simulate ---------------------------------------------------------------------

_SIM: dict[str, object] = {}


def _dip_lqr():
    if not _SIM:
        _SIM["model"] = lab.double_pendulum()
        _SIM["ctrl"] = controllers.make("lqr", _SIM["model"])
    return _SIM["model"], _SIM["ctrl"]


SHORT = st.sampled_from([0.01, 0.02, 0.05])  # valid and short: a trial of <= 500 steps
STEPS = st.sampled_from([1e-3, 5e-4, 1e-4])


@st.composite
def simulate_arguments(draw):
    broken = draw(st.sets(st.sampled_from(["t_final", "dt", "record_dt", "x0", "push"])))
    kw = {
        "t_final": draw(NUMBERS if "t_final" in broken else SHORT),
        "dt": draw(NUMBERS if "dt" in broken else STEPS),
        "record_dt": draw(NUMBERS if "record_dt" in broken else STEPS),
    }
    if "x0" in broken:
        kw["x0"] = draw(st.one_of(st.lists(NUMBERS, max_size=6), SCALARS))
    push = draw(st.sampled_from(["impulse", "push", "none"]))
    field = {
        "impulse": ["magnitude_Ns", "link", "at", "t"],
        "push": ["force_N", "duration_s", "link", "at", "t"],
        "none": [],
    }[push]
    bad = draw(st.sampled_from(field)) if field and "push" in broken else None
    args = {"magnitude_Ns": 3.0, "force_N": 50.0, "duration_s": 0.01, "link": -1, "at": 0.5}
    args["t"] = 0.0
    if bad:
        args[bad] = draw(VALUES)
    names = broken - {"push"} | ({bad} if bad else set())
    return kw, push, args, names


@examples(100)
@given(simulate_arguments())
def test_simulate_runs_or_names_the_argument(arguments):
    kw, push, args, names = arguments
    t_final, dt = kw["t_final"], kw["dt"]
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (t_final, dt)):
        # A valid trial of 2 * 10^4 to 10^7 steps is not bad input, only long (up to
        # ~100 s): leave it out, so that the property stays fast.
        assume(not (dt > 0 and math.isfinite(t_final / dt) and 2e4 < t_final / dt <= 1e7))
    model, ctrl = _dip_lqr()
    try:
        if push == "impulse":
            kw["disturbance"] = lab.Impulse(
                args["magnitude_Ns"], link=args["link"], at=args["at"], t=args["t"]
            )
        elif push == "push":
            kw["disturbance"] = lab.Push(
                args["force_N"], args["duration_s"], link=args["link"], at=args["at"], t=args["t"]
            )
        tr = lab.simulate(model, ctrl, **kw)
    except ValueError as err:
        assert names and any(n in str(err) for n in names), (str(err), names)
        return
    t_end, dt = float(kw["t_final"]), float(kw["dt"])
    assert tr.t[-1] == pytest.approx(t_end, abs=dt)  # ran to t_final, to a step
    assert np.isfinite(tr.t).all()


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"t_final": 0.01, "dt": 1e-300}, "dt"),  # 10^298 steps: was a numpy error
        ({"t_final": 0.01, "dt": 1e-12}, "dt"),  # 10^10 steps: was a MemoryError
        ({"t_final": 0.01, "dt": 1e-3, "record_dt": 1e300}, None),  # was a hang
        ({"t_final": "0.01"}, "t_final"),  # a string: was accepted by float()
        ({"t_final": 0.01, "dt": 1e-3, "x0": ""}, "x0"),  # was numpy's message alone
    ],
)
def test_what_fuzzing_found_in_simulate(kw, name):
    """Found by the property above (or by reading it): each is now an error naming the
    argument, or (a recording step longer than the trial) one sample per trial end."""
    model, ctrl = _dip_lqr()
    if name is None:
        tr = lab.simulate(model, ctrl, **kw)
        assert tr.t.tolist() == [0.0, kw["t_final"]]  # the start and the end, nothing between
        return
    with pytest.raises(ValueError, match=name):
        lab.simulate(model, ctrl, **kw)


def test_huge_integer_times_are_taken_as_floats():
    """Found by ``make fuzz``: ``t_final = 2**64, dt = 2**60`` (16 steps, valid) ended in
    numpy's ``OverflowError`` (Python ints past 2**63 in integer arithmetic)."""
    model, ctrl = _dip_lqr()
    tr = lab.simulate(model, ctrl, t_final=2**64, dt=2**60, record_dt=2**60)
    assert tr.t[-1] == 2.0**64 and len(tr.t) == 17  # 16 steps of 2**60 s, each recorded


def test_what_fuzzing_found_in_controllers_and_studies():
    """Found by ``make fuzz``: a 200,000-value Q was made a 200,000 x 200,000 diagonal
    (a 298 GiB MemoryError) before its length was checked; a sensing delay given as a
    string reached ``float()``."""
    with pytest.raises(ValueError, match="Q = "):
        controllers.make("clqr", _model("clqr"), Q=[1.0] * 200_000)
    with pytest.raises(ValueError, match="R = .*positive definite"):  # OSQP's bare code 4
        controllers.make("clqr", _model("clqr"), R=[-1.0, 1])
    with pytest.raises(ValueError, match="Kp = "):
        controllers.make("tracking", _model("tracking"), Kp=[1.0] * 200_000)
    bad = {**BASE, "sensing": {"delay_s": ""}}
    with pytest.raises(ValueError, match=r"fz\.toml.*delay_s"):
        S.from_dict(bad, file=FILE)
    # a link of 1e300 m overflowed (OverflowError) when its inertia was computed
    huge = {**BASE, "model": {"params": {"L2": 1e300}}}
    with pytest.raises(ValueError, match=r"fz\.toml.*length_m = 1e\+300.*\(0, 1000\]"):
        S.from_dict(huge, file=FILE)
    # nmpc_rt's RK4 substep of 1e-300 s asked for more substeps than an int holds, and
    # the stage builder ended in an UnboundLocalError (the integrated merge's make fuzz)
    with pytest.raises(ValueError, match=r"max_step_s = 1e-300 .*\[0.0001, 1.0\]"):
        controllers.make("nmpc_rt", _model("nmpc_rt"), max_step_s=1e-300)
    # a 7950 s clqr lookahead asked numpy for a 9.2 TiB matrix
    with pytest.raises(ValueError, match=r"horizon_s = 7950.*at most 2000 periods"):
        controllers.make("clqr", _model("clqr"), horizon_s=7950)


# --- compare-human recordings ---------------------------------------------------------

CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "nan", "x", "1e999", "--", '"', "0.1,0.2"]),
    st.floats(-1, 1).map(lambda v: f"{v:.4f}"),
)


@st.composite
def recordings(draw):
    columns = draw(
        st.lists(
            st.sampled_from(["t_s", "ankle_rad", "hip_rad", "cop_m", "note", "t_s"]),
            max_size=5,
        )
    )
    n = draw(st.integers(0, 12))
    rows = []
    t = draw(st.floats(-0.5, 0.5))
    for _ in range(n):
        t += draw(st.sampled_from([0.01, 0.01, 0.01, 0.0, -0.01]))
        row = [f"{t:.3f}" if c == "t_s" else draw(CELLS) for c in columns]
        if draw(st.integers(0, 9)) == 0 and row:  # now and then, one broken cell
            row[draw(st.integers(0, len(row) - 1))] = draw(CELLS)
        rows.append(",".join(row))
    text = "\n".join([",".join(columns), *rows]) + "\n"
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=64))
    return text


@examples(150)
@given(recordings(), st.booleans())
def test_a_recording_loads_or_names_the_file(tmp_path, content, baseline):
    path = tmp_path / "rec.csv"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    try:
        rec = load_recording(path, baseline=baseline)
    except ValueError as err:
        assert "rec.csv" in str(err)
        if "non-numeric" in str(err):  # a bad cell: the message names its column
            assert any(c in str(err) for c in ("t_s", "ankle_rad", "hip_rad", "cop_m"))
        return
    # loaded: time increasing, every channel finite and as long as the time
    assert (np.diff(rec.t) > 0).all() and rec.t.size >= 4
    for name, y in rec.channels.items():
        assert y.shape == rec.t.shape and np.isfinite(y).all(), name
