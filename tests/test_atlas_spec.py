"""The atlas study's file (lab.engine.atlas_spec): read with the study schema's
machinery, so that a misspelt key is refused naming it, every mistake is listed at
once, and the search is on the fraction of the kernel.  Oracles: the keys written in
the test's own TOML and the documented defaults."""

from __future__ import annotations

import pytest
from test_atlas import TINY  # the one tiny atlas study of the tests

from lab.engine import atlas, atlas_spec


def load_text(tmp_path, text: str):
    path = tmp_path / "a.toml"
    path.write_text(text)
    return atlas_spec.load(path)


def refused(tmp_path, text: str) -> str:
    with pytest.raises(ValueError) as err:
        load_text(tmp_path, text)
    assert "a.toml" in str(err.value)
    return str(err.value)


def test_the_atlas_module_keeps_the_loaders_names():
    assert atlas.load is atlas_spec.load and atlas.AtlasSpec is atlas_spec.AtlasSpec
    assert atlas.available() == ["atlas"]
    assert atlas.is_atlas("atlas") and not atlas.is_atlas("paper-fig6")


def test_the_shipped_atlas_reads_as_written():
    spec = atlas.load("atlas")
    assert spec.slices == ("push", "lean") and spec.rays == 36
    assert spec.kernel_params == {"intervals": 120} and spec.chain
    assert spec.search == atlas_spec.AtlasSearchSpec(1.25, 0.01, 6)
    assert spec.controllers == ("lqr", "lqr_sat", "clqr", "copr", "copr_hip")
    assert spec.simulation == {"t_final_s": 5.0, "dt_s": 1e-4, "record_dt_s": 1e-3}
    assert spec.foot == (-0.1, 0.1)
    assert spec.model == {
        "builder": "double_pendulum",
        "params": {"m1": 35.0, "m2": 35.0, "L1": 1.0, "L2": 1.0},
    }


def test_the_search_is_on_the_fraction_of_the_kernel(tmp_path):
    spec = load_text(tmp_path, TINY.replace("high_frac = 1.25", "high_frac = 1.5"))
    assert spec.search.high_frac == 1.5 and spec.search.resolution_frac == 0.01
    grid = spec.search.bisection()  # the grid the bisection walks: 0 to 1.5 by 0.01
    assert (grid.low_Ns, grid.high_Ns, grid.resolution_Ns, grid.probes) == (0.0, 1.5, 0.01, 6)


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("rays = 4", "rayz = 4", "rayz"),
        ("intervals = 30", "intervalz = 30", "intervalz"),
        ("high_frac = 1.25", "high_Ns = 1.25", "high_Ns"),  # the impulse's name is refused
        ("probes = 6", "probes = 6\nprobe = 3", "probe"),
        ('name = "lqr"', 'name = "lqr"\nparams = { k = 1.0 }', "params"),
        ('name = "atlas-tiny"', 'name = "atlas-tiny"\ntitel = "x"', "titel"),
        ("[atlas]", "colour = 'red'\n[atlas]", "colour"),
        ("[kernel]", "[simulation]\ndt = 1e-4\n[kernel]", "dt"),
        ("[kernel]", "[failure]\nfoot = [-0.1, 0.1]\n[kernel]", "foot"),
    ],
)
def test_a_misspelt_key_is_refused_naming_it(tmp_path, old, new, key):
    message = refused(tmp_path, TINY.replace(old, new))
    assert "unknown key" in message and key in message


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("rays = 4", "rays = 2", "rays"),
        ('slices = ["lean"]', 'slices = ["sideways"]', "slices"),
        ('name = "lqr"', 'name = "nope"', "nope"),
        ('kind = "atlas"', 'kind = "grid"', "kind"),
        ("resolution_frac = 0.01", "resolution_frac = 2.0", "resolution_frac"),
        ("resolution_frac = 0.01", "resolution_frac = 0.3", "high_frac"),  # not a multiple
        ("probes = 6", "probes = 1", "probes"),
        ("intervals = 30", "intervals = 30.5", "intervals"),
        ("[kernel]", "[simulation]\nengine = 'mujoco'\n[kernel]", "engine"),
        ("[kernel]", "[simulation]\ndt_s = -1.0\n[kernel]", "dt_s"),
        ("[kernel]", "[failure]\nrest_angle_rad = -1.0\n[kernel]", "rest_angle_rad"),
        ("m1 = 35.0", "m1 = -35.0", "mass_kg"),
    ],
)
def test_a_bad_value_is_refused_naming_the_key(tmp_path, old, new, key):
    assert key in refused(tmp_path, TINY.replace(old, new))


def test_every_mistake_of_an_atlas_is_listed_at_once(tmp_path):
    text = (
        TINY.replace("rays = 4", "rays = 2")
        .replace("probes = 6", "probez = 6")
        .replace('name = "lqr"', 'name = "nope"')
    )
    lines = refused(tmp_path, text).splitlines()
    assert "3 mistakes" in lines[0]
    for key in ("rays", "probez", "nope"):
        (line,) = [line for line in lines[1:] if key in line]  # exactly one line each
        assert "a.toml" in line


def test_an_unknown_atlas_name_or_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="not defined.*atlas"):
        atlas.load("no-such-atlas")
    with pytest.raises(ValueError, match="does not exist"):
        atlas.load(tmp_path / "missing.toml")


def test_a_file_that_is_not_toml_is_no_atlas_and_no_traceback(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[study\nkind = 'atlas'\n")
    assert not atlas.is_atlas(bad)
    with pytest.raises(ValueError, match="not valid TOML"):
        atlas.load(bad)
