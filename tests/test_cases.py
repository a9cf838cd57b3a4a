"""Cases (lab.engine.cases): running a description never raises, a kept trajectory is
stored every ``trajectory_dt_s`` (whole records), and a trial's verdict follows the
study's criterion.  The engines' verdicts are faked in a trajectory's meta: the oracle
is the meta itself, not MuJoCo."""

from __future__ import annotations

import math
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from lab.engine import cases
from lab.engine.store import bytes_to_frame, case_key

RULE = {
    "survived": True,
    "failure": "",
    "failure_time_s": math.nan,
    "failure_detail": "",
    "max_cop_m": 0.05,
}


def test_the_rule_keeps_the_failure_criteria_verdict():
    meta = {"engine": "mujoco", "physics": {"failure": "fell", "failure_time": 1.0, "detail": ""}}
    assert cases.verdict(RULE, meta, "rule") == RULE


def test_physics_takes_the_engines_verdict():
    meta = {
        "engine": "mujoco",
        "physics": {"failure": "foot_roll", "failure_time": 0.42, "detail": "heel lifted"},
    }
    got = cases.verdict(RULE, meta, "physics")
    assert got["survived"] is False and got["failure"] == "foot_roll"
    assert got["failure_time_s"] == 0.42 and got["failure_detail"] == "heel lifted"
    assert got["max_cop_m"] == RULE["max_cop_m"]  # the other metrics are the trial's
    ok = cases.verdict(
        {**RULE, "survived": False, "failure": "cop"},
        {"physics": {"failure": None, "failure_time": None, "detail": "stood"}},
        "physics",
    )
    assert ok["survived"] is True and ok["failure"] == "" and math.isnan(ok["failure_time_s"])


def test_physics_without_a_physical_verdict_is_an_error():
    with pytest.raises(ValueError, match="meta\\['physics'\\]"):
        cases.verdict(RULE, {"engine": "lab"}, "physics")
    with pytest.raises(ValueError, match="criterion = 'feel'"):
        cases.verdict(RULE, {}, "feel")


def test_the_contact_quantities_join_the_record_when_present():
    meta = {"first_roll_s": None, "max_foot_pitch_rad": 0.125, "max_slip_m": 0.0}
    got = cases.verdict(RULE, meta)
    assert math.isnan(got["first_roll_s"]) and got["max_foot_pitch_rad"] == 0.125
    assert got["max_slip_m"] == 0.0
    assert set(cases.verdict(RULE, {"engine": "lab"})) == set(RULE)  # the lab's: none


def test_an_unknown_case_kind_is_an_error_record_not_an_exception():
    rec = cases.run_case({"kind": "nope", "code": "x"})
    assert rec["status"] == "error" and rec["result"] is None
    assert "case kind = 'nope' is not allowed" in rec["error"]
    assert rec["key"] == case_key({"kind": "nope", "code": "x"})


class FakeTrajectory:
    """Records every 1 ms: ``to_frame(every)`` keeps every ``every``-th."""

    meta = {"record_dt": 1e-3}

    def to_frame(self, every=1):
        t = np.arange(0, 101) * 1e-3
        return pd.DataFrame({"t_s": t[::every], "x": np.sin(t[::every])})


@pytest.fixture
def fake_study(tmp_path, monkeypatch):
    """A Python study module whose run() returns a summary and a FakeTrajectory."""
    import inspect

    (tmp_path / "fake_py_study.py").write_text(
        "import numpy as np\nimport pandas as pd\n\n\n"
        + textwrap.dedent(inspect.getsource(FakeTrajectory))
        + "\n\ndef run(name, **variant):\n"
        + '    return {"summary": {"name": name, **variant}, "trajectory": FakeTrajectory()}\n'
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "fake_py_study"
    sys.modules.pop("fake_py_study", None)


@pytest.mark.parametrize("dt_s, every", [(None, None), (1e-3, 1), (0.01, 10), (0.0149, 15)])
def test_a_python_case_keeps_its_trajectory_every_dt(fake_study, dt_s, every):
    desc = {
        "kind": "python",
        "module": fake_study,
        "study": "s",
        "variant": {"k": 2},
        "trajectory_dt_s": dt_s,
        "code": "x",
    }
    rec = cases.run_case(desc)
    assert rec["status"] == "ok", rec["error"]
    assert rec["result"] == {"name": "s", "k": 2}
    if every is None:
        assert rec["trajectory"] is None
        return
    frame = bytes_to_frame(rec["trajectory"])
    want = FakeTrajectory().to_frame(every)
    np.testing.assert_array_equal(frame["t_s"], want["t_s"])


def test_the_fingerprint_is_16_hex_digits_and_stable():
    a, b = cases.code_fingerprint(), cases.code_fingerprint()
    assert a == b and len(a) == 16 and int(a, 16) >= 0
