"""Tests of the kernel along a ray (lab.analysis.kernel) and its references.

Oracles: the recoverability bound (the impulse ray is its special case), the symmetry
of the model, the foot and the limits (point symmetry of the kernel), an independent
construction of the hip-locked kernel (a scipy ODE of braking at the CoP limit, no
nonlinear program) and the linear inverted pendulum's capture region (closed form).
The fast tests use coarse grids (30 or 60 intervals); the default grid is `slow`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math

import numpy as np
import pytest

import controllers
import lab
from lab.analysis.bound import recoverability_bound
from lab.analysis.kernel import (
    impulse_direction,
    kernel_ray,
    kernel_rays,
    slice_basis,
    slice_direction,
)
from lab.analysis.references import HipLockedKernel, RigidPendulum, lip_capture_scale
from lab.cli.kernel import add_cli


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


@pytest.fixture(scope="module")
def bound30(fig4):
    return recoverability_bound(fig4, intervals=30, warm_start=None)


@pytest.fixture(scope="module")
def lean40(fig4):
    """The free-hip kernel on the lean ray at 40 degrees, 60 intervals."""
    return kernel_ray(fig4, slice_direction(fig4, "lean", math.radians(40)), intervals=60)


@pytest.fixture(scope="module")
def locked(fig4):
    return HipLockedKernel.from_model(fig4)


# --------------------------------------------------------------------------------------
# one program, one result type
# --------------------------------------------------------------------------------------
def test_the_bound_and_the_kernel_take_the_programs_keywords_with_one_default():
    """Both take every keyword of the recovery program, keyword-only beside the foot,
    with the same defaults (written once: ``lab.analysis.recovery.PROGRAM_KEYWORDS``)."""
    import inspect

    from lab.analysis.recovery import PROGRAM_KEYWORDS, recovery_program

    bound = inspect.signature(recoverability_bound).parameters
    ray = inspect.signature(kernel_ray).parameters
    program = inspect.signature(recovery_program).parameters
    for name in PROGRAM_KEYWORDS:
        assert name in program, name
        assert bound[name].default == ray[name].default, name


def test_the_bounds_result_is_the_kernels_type_with_its_direction(fig4, bound30):
    """A BoundResult is a RecoveryResult whose direction is the impulse ray and whose
    scale is the impulse; both summaries have the same lines after the first."""
    from lab.analysis.kernel import KernelResult
    from lab.analysis.motion import RecoveryResult

    assert isinstance(bound30, RecoveryResult) and not isinstance(bound30, KernelResult)
    assert bound30.impulse_Ns == bound30.scale
    np.testing.assert_allclose(bound30.direction, impulse_direction(fig4), rtol=1e-12)
    np.testing.assert_allclose(bound30.x0[2:], bound30.v0, rtol=1e-6)  # the start knot
    lines = bound30.summary().splitlines()
    assert "impulse at link 1 at 0.5" in lines[0]
    assert lines[1].startswith("discretization: ") and lines[3].startswith("dense check (")
    assert lines[-1].startswith("start state x0 = ")


# --------------------------------------------------------------------------------------
# the bound is the impulse ray
# --------------------------------------------------------------------------------------
def test_the_impulse_ray_is_the_bound(fig4, bound30):
    bound = bound30
    ray = kernel_ray(fig4, impulse_direction(fig4), intervals=30, warm_start_scale=15.0)
    assert ray.success, ray.status
    # 0.5 %: the required tolerance; the same program from the same guess agrees to rounding
    assert ray.scale == pytest.approx(bound.impulse_Ns, rel=0.005)
    np.testing.assert_allclose(ray.x0[2:], bound.v0, rtol=0.005)  # the same start state


def test_the_torso_middle_push_ray_of_the_push_slice_is_the_bound(fig4, bound30):
    d = slice_direction(fig4, "push", math.pi / 4)
    unit = impulse_direction(fig4)
    # the torso-middle push moves both joints at one rate (independent check of the slice)
    assert unit[2] == pytest.approx(unit[3], rel=1e-12)  # rounding only
    ray = kernel_ray(fig4, d, intervals=30)
    bound = bound30
    impulse = ray.scale * d[2] / unit[2]
    # 0.5 %: the required tolerance (a differently scaled variable, another local optimum)
    assert impulse == pytest.approx(bound.impulse_Ns, rel=0.005)


@pytest.mark.slow
def test_the_torso_middle_push_ray_equals_paper_fig6s_bound_on_the_default_grid(fig4):
    bound = recoverability_bound(fig4)  # paper-fig6's bound: the default program
    d = slice_direction(fig4, "push", math.pi / 4)
    scale = 15.0 * impulse_direction(fig4)[2] / d[2]  # the bound's 15 N s guess, on this ray
    ray = kernel_ray(fig4, d, warm_start="copr", warm_start_scale=scale)
    impulse = ray.scale * d[2] / impulse_direction(fig4)[2]
    assert impulse == pytest.approx(bound.impulse_Ns, rel=0.005)  # 0.5 %: the required tolerance


# --------------------------------------------------------------------------------------
# symmetry
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("slice_name", "angle", "hip_locked"),
    [("push", 0.3, False), ("push", 2.0, False), ("lean", 0.5, True), ("lean", 2.2, False)],
)
def test_the_kernel_is_point_symmetric(fig4, slice_name, angle, hip_locked):
    kw = dict(intervals=30, hip_locked=hip_locked)
    a = kernel_ray(fig4, slice_direction(fig4, slice_name, angle), **kw)
    b = kernel_ray(fig4, slice_direction(fig4, slice_name, angle + math.pi), **kw)
    assert a.success and b.success, (a.status, b.status)
    # 1 %: the required tolerance; the program is mirror symmetric, only IPOPT's path is not
    assert a.scale == pytest.approx(b.scale, rel=0.01)


# --------------------------------------------------------------------------------------
# the hip-locked kernel against its independent construction
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("deg", [0, 40, 90, 130, 200])
def test_hip_locked_program_matches_the_braking_construction(fig4, locked, deg):
    d = slice_direction(fig4, "lean", math.radians(deg))
    ref = locked.ray_scale(d[0], d[2])
    res = kernel_ray(fig4, d, hip_locked=True, intervals=60)
    assert res.success, res.status
    # 1 %: the required tolerance; the 3 s horizon alone costs ~3 e^(-w T) = 0.09 %
    assert res.scale == pytest.approx(ref, rel=0.01)
    # and the program, a lower estimate, does not beat the exact boundary (0.1 %: IPOPT's
    # tolerance and the dense check's 1e-3 slack)
    assert res.scale <= ref * 1.001


@pytest.mark.slow
def test_hip_locked_program_matches_the_construction_on_every_lean_ray(fig4, locked):
    """All 36 rays of the atlas's lean slice, each warm-started from its neighbour."""
    prev, worst = None, 0.0
    for k in range(36):
        d = slice_direction(fig4, "lean", 2 * math.pi * k / 36)
        res = kernel_ray(fig4, d, hip_locked=True, intervals=60, warm_start=prev)
        assert res.success, (k, res.status)
        worst = max(worst, abs(res.scale / locked.ray_scale(d[0], d[2]) - 1.0))
        prev = res
    assert worst < 0.01  # 1 %: the required tolerance


def test_the_braking_construction_gives_back_the_exact_impulse_bound(fig4, locked):
    """On the impulse ray (angle 0, rate h_p P / I) the band's boundary is the exact
    nonlinear rigid-pendulum bound of lab.analysis.references (a closed form)."""
    rp = RigidPendulum.from_model(fig4)
    rate_per_Ns = rp.lever_m / rp.inertia_kgm2
    s = locked.ray_scale(0.0, rate_per_Ns)
    # 1e-6: two quadratures of one integral (solve_ivp at rtol 1e-10, the closed form)
    assert s == pytest.approx(rp.nonlinear_impulse(0.1), rel=1e-6)


def test_the_linearized_band_is_the_capture_strip(fig4, locked):
    """Close to rest the band is the linearized ``|a + b| <= 1`` of the lean slice."""
    B = slice_basis(fig4, "lean")
    for angle in (0.0, 0.6, 1.2, 1.9):
        a, b = math.cos(angle), math.sin(angle)
        s = locked.ray_scale(B[0, 0] * a, B[2, 1] * b)
        # 2 %: nonlinear terms of order (d / l)^2 and k d / l, and the angle's sin q
        assert s == pytest.approx(1.0 / abs(a + b), rel=0.02)


def test_lip_capture_scale_is_the_capture_point_rule():
    w = math.sqrt(9.81 / 1.0)
    # 1e-12: rounding; x + v / w = d exactly at the returned scale
    s = lip_capture_scale(0.05, 0.1, 1.0)
    assert s * (0.05 + 0.1 / w) == pytest.approx(0.1, rel=1e-12)
    assert lip_capture_scale(0.1, -0.1 * w, 1.0) == math.inf


# --------------------------------------------------------------------------------------
# no controller beyond the kernel
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["lqr", "copr"])
def test_no_controller_survives_beyond_the_kernel(fig4, lean40, name):
    """A controller started on a lean ray 5 % beyond the program's kernel falls (5 %: the
    60-interval grid's underestimate, 2.2 % on the push ray, see docs/atlas.md)."""
    x0 = 1.05 * lean40.x0
    tr = lab.simulate(fig4, controllers.make(name, fig4), None, t_final=3.0, x0=x0)
    assert not tr.recovered


# --------------------------------------------------------------------------------------
# the warm start from a neighbouring ray
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("slice_name", "angle"), [("push", 0.0), ("lean", 0.7)])
def test_a_ray_warm_started_from_its_neighbour_finds_the_cold_rays_scale(fig4, slice_name, angle):
    """The oracle is the same ray solved cold (from rest, its own path to the optimum).

    40 intervals: on the coarsest grids the program has local optima a few tenths of a
    percent apart, and IPOPT's adaptive and monotone barrier rules reach different ones
    from rest (push 10 deg on 30 intervals: 0.38329 adaptive against 0.38479 monotone;
    lean 50 deg on 60: 1.15674 against 1.15505); on 40 they agree to 1.1e-4 and 2e-7 on
    these two rays, and on the atlas's 120 to 3.4e-6 on all 72 rays (docs/atlas.md)."""
    step = 2 * math.pi / 36  # the atlas's neighbouring rays
    prev = kernel_ray(fig4, slice_direction(fig4, slice_name, angle), intervals=40)
    d = slice_direction(fig4, slice_name, angle + step)
    cold = kernel_ray(fig4, d, intervals=40)
    warm = kernel_ray(fig4, d, intervals=40, warm_start=prev)
    assert cold.success and warm.success, (cold.status, warm.status)
    # 1e-4: both stop at IPOPT's tol 1e-8 from different starts; the dense check's added
    # points differ (the warm one starts with its neighbour's), which moves s by ~1e-6
    assert warm.scale == pytest.approx(cold.scale, rel=1e-4)
    np.testing.assert_allclose(warm.x0, warm.scale * d, rtol=1e-12)  # the start on this ray
    # the point of the warm start: far fewer iterations than the cold solve (measured
    # 15-31 against 169-323 on 120 intervals; a factor 2 leaves room on this grid)
    assert warm.iterations < cold.iterations / 2, (warm.iterations, cold.iterations)


def test_a_neighbour_of_another_program_warm_starts_from_its_motion_only(fig4):
    """A neighbour on another grid or with other constraints cannot lend its multipliers:
    its motion is resampled (the general warm start) and the ray is solved as before."""
    d0, d1 = slice_direction(fig4, "push", 0.0), slice_direction(fig4, "push", 0.17)
    coarse = kernel_ray(fig4, d0, intervals=20)
    other_foot = kernel_ray(fig4, d0, intervals=30, foot=(-0.1, 0.12))
    cold = kernel_ray(fig4, d1, intervals=30)
    for prev in (coarse, other_foot):
        res = kernel_ray(fig4, d1, intervals=30, warm_start=prev)
        assert res.success, res.status
        # 0.5 %: the required tolerance (another start, possibly another local optimum)
        assert res.scale == pytest.approx(cold.scale, rel=0.005)


def test_kernel_rays_chains_near_neighbours_only(fig4):
    """The atlas's chain: a ray 10 degrees on starts from its neighbour, one 80 degrees
    on (beyond NEAR_RAD) from rest, and each scale is the ray's own cold scale."""
    angles = [0.0, math.radians(10), math.radians(90)]
    dirs = [slice_direction(fig4, "push", a) for a in angles]
    chain = kernel_rays(fig4, dirs, intervals=40)
    assert [r.options["start"] for r in chain] == ["rest", "neighbour's multipliers", "rest"]
    cold = kernel_ray(fig4, dirs[1], intervals=40)
    # 1e-4: as in the test above (IPOPT's tol from two starts, other added points; 40
    # intervals for the reason given there: on 20, 0.37386 warm against 0.37048 cold)
    assert chain[1].scale == pytest.approx(cold.scale, rel=1e-4)


# --------------------------------------------------------------------------------------
# CLI and bad input
# --------------------------------------------------------------------------------------
def test_cli_prints_the_scale_last(fig4, locked):
    parser = argparse.ArgumentParser(prog="balance-lab")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["kernel", "--slice", "lean", "--angle", "0", "--hip-locked", "--intervals", "30"]
    )
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = args.func(args)
    assert code == 0
    last = float(out.getvalue().strip().splitlines()[-1])
    d = slice_direction(fig4, "lean", 0.0)
    assert last == pytest.approx(locked.ray_scale(d[0], d[2]), rel=0.01)  # 1 %: as above


def test_bad_arguments_are_refused(fig4):
    with pytest.raises(ValueError, match="direction"):
        kernel_ray(fig4, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="direction"):
        kernel_ray(fig4, [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="hip_locked"):
        kernel_ray(fig4, [0.0, 0.1, 0.0, 0.0], hip_locked=True)
    with pytest.raises(ValueError, match="slice"):
        slice_direction(fig4, "sideways", 0.0)
    with pytest.raises(ValueError, match="warm_start_scale"):
        kernel_ray(fig4, [0.1, 0.0, 0.0, 0.0], warm_start_scale=-1.0)
    with pytest.raises(ValueError, match="foot"):
        kernel_ray(fig4, [0.1, 0.0, 0.0, 0.0], foot=(0.1, 0.2))


def test_the_face_exports_kernel_ray():
    assert lab.kernel_ray is kernel_ray
