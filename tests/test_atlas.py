"""Tests of the atlas driver (lab.engine.atlas) and its report (lab.reports.atlas).

A tiny atlas (the lean slice, 4 rays, a 30-interval kernel, lqr) run in-process: its
table has the required columns, the kernel is point-symmetric, no controller exceeds it
beyond resolution plus the grid's error, a second run is served from the store
bit for bit, and the report writes every file.  Oracles: the symmetry of the model and
the kernel bound (a controller cannot beat the best admissible torque history).
"""

from __future__ import annotations

import math

import pandas as pd
import pytest

from lab.engine import atlas, runner
from lab.engine.table import StudyTable
from lab.reports.atlas import write_atlas

TINY = """
[study]
kind = "atlas"
name = "atlas-tiny"
[model]
builder = "double_pendulum"
params = { m1 = 35.0, m2 = 35.0, L1 = 1.0, L2 = 1.0 }
[atlas]
slices = ["lean"]
rays = 4
[kernel]
intervals = 30
[search]
high_frac = 1.25
resolution_frac = 0.01
probes = 6
[[controller]]
name = "lqr"
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = tmp_path_factory.mktemp("atlas")
    path = folder / "tiny.toml"
    path.write_text(TINY)
    spec = atlas.load(path)
    results, stats = runner.execute([spec], out=folder / "out", jobs=1)
    res = results[spec.name]
    return spec, folder, res.table, res.extra["coverage"], stats


def test_the_table_has_the_issues_columns(tiny):
    _, _, table, cover, _ = tiny
    assert list(table.columns[:6]) == list(atlas.TABLE_COLUMNS)
    assert set(table["controller"]) == {"kernel", "lqr"}
    assert len(table) == 2 * 4
    assert list(cover.columns[:3]) == ["slice", "controller", "coverage"]
    assert (table["error"] == "").all(), table["error"].tolist()


def test_the_atlas_kernel_is_point_symmetric(tiny):
    table = tiny[2]
    k = table[table["controller"] == "kernel"].set_index("angle_rad")["scale"]
    for a in (0.0, math.pi / 2):
        # 1 %: the required tolerance for the mirror-symmetric program
        assert k[a] == pytest.approx(k[a + math.pi], rel=0.01)


def test_no_controller_exceeds_the_kernel(tiny):
    table = tiny[2]
    c = table[table["controller"] != "kernel"]
    # 0.01: the search's resolution; 0.06: the 30-interval grid's underestimate of the
    # kernel (5.4 % on the push ray at 30 intervals against the extrapolated bound)
    assert (c["fraction_of_kernel"] <= 1.0 + 0.01 + 0.06).all()
    assert c["monotone"].all()  # the star-shape assumption, checked by the probes


def test_coverage_is_the_polar_area_ratio(tiny):
    table, cover = tiny[2], tiny[3]
    lqr = table[table["controller"] == "lqr"]
    # an independent evaluation: trapezoid of s^2 / 2 over the closed circle of rays
    th = 2 * math.pi / len(lqr)
    area = 0.5 * th * (lqr["scale"] ** 2).sum()
    kern = 0.5 * th * (lqr["kernel_scale"] ** 2).sum()
    row = cover[cover["controller"] == "lqr"].iloc[0]
    assert row["coverage"] == pytest.approx(area / kern, rel=1e-12)  # rounding only
    assert 0.0 < row["coverage"] < 1.0


def test_a_second_run_is_served_from_the_store(tiny):
    spec, folder, table, _, _ = tiny
    again, stats = runner.execute([spec], out=folder / "out", jobs=1)
    assert stats.computed == 0 and stats.from_store > 0
    pd.testing.assert_frame_equal(again[spec.name].table, table)


def test_the_report_writes_every_file(tiny):
    spec, folder, table, cover, stats = tiny
    res = StudyTable(table, kind="atlas", extra={"coverage": cover})
    out = write_atlas(spec, res, folder / "report", stats)
    for name in ("table.csv", "coverage.csv", "summary.md", "manifest.json", "coverage.png"):
        assert (out / name).exists(), name
    assert (out / "atlas-lean.png").exists()
    full = pd.read_csv(out / "table.csv")
    assert {"hip-locked kernel", "LIP capture region"} <= set(full["controller"])


def test_bad_atlas_files_are_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace("rays = 4", "rays = 2"))
    with pytest.raises(ValueError, match="rays"):
        atlas.load(bad)
    bad.write_text(TINY.replace('name = "lqr"', 'name = "nope"'))
    with pytest.raises(ValueError, match="nope"):
        atlas.load(bad)
    bad.write_text(TINY.replace('slices = ["lean"]', 'slices = ["sideways"]'))
    with pytest.raises(ValueError, match="slices"):
        atlas.load(bad)
    with pytest.raises(ValueError, match="not defined"):
        atlas.load("no-such-atlas")
    assert atlas.is_atlas("atlas")
    assert not atlas.is_atlas("paper-fig6")
