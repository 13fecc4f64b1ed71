"""Sparse-data registration end to end: a synthetic case generated on one phantom mesh
and registered on a coarser one; the noise estimate; the noise-aware stop."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

import liverreg as lr
from liverreg.sparse import (
    PoseProjectedFunctional,
    SparseRegistration,
    estimate_noise,
    view_zones,
)
from liverreg.synthetic import SparseCase, generate_sparse_case, input_tetrahedra
from liverreg.targets import TargetInterpolator, tre

MATERIAL = lr.LinearElastic(20e3, 0.45)


def built_phantom(size: float) -> lr.Body:
    """A phantom remeshed at ``size`` by gmsh."""
    from phantom import build_phantom

    return lr.load_mesh(build_phantom(size))


@pytest.fixture(scope="module")
def setting():
    gen = lr.load_mesh(ROOT / "meshes" / "phantom.msh")
    reg = built_phantom(0.011)
    # direct solves: the precomputed response would cost more than this test's runs
    return gen, lr.ForwardModel(gen, MATERIAL), SparseRegistration(reg, MATERIAL,
                                                                   reduced_operator=False)


def test_optimal_control_beats_rigid_on_a_clean_case(setting):
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=4, coverage=(0.36, 0.44), model=gm)
    interp = TargetInterpolator(sr.body, case.targets)
    rigid = tre(sr.rigid_only(case.cloud).map(interp), case.targets_true)
    res = sr.register(case.cloud, rigid=False, maxiter=150)
    oc = tre(res.map(interp), case.targets_true)
    none = tre(case.targets, case.targets_true)
    assert oc.mean < 0.5 * rigid.mean < 0.5 * none.mean, (oc.mean, rigid.mean, none.mean)
    assert res.displacement.shape == (sr.body.n_input, 3)
    assert np.allclose(res.positions, sr.body.input_points + res.displacement)
    assert np.allclose(res.nodal_forces.sum(axis=0), res.force)


def test_noise_aware_stop_ends_before_fitting_the_noise(setting):
    gen, gm, sr = setting
    sigma = 0.001
    case = generate_sparse_case(gen, MATERIAL, seed=5, coverage=(0.28, 0.36), noise=sigma,
                                model=gm)
    est = estimate_noise(case.cloud)
    assert abs(est - sigma) < 0.15 * sigma, est
    stopped = sr.register(case.cloud, rigid=False)  # noise estimated
    assert stopped.reason.startswith("discrepancy principle"), stopped.reason
    assert stopped.noise_estimated and stopped.noise == pytest.approx(est)
    assert sigma <= stopped.rms <= 1.15 * 1.05 * sigma  # at the noise level, not below
    # never a worse fit than the rigid-only one (6 parameters: its RMS^2 ~ sigma^2 (1 - 6/m))
    rigid_only = sr.rigid_only(case.cloud)
    m = len(case.cloud)
    assert stopped.rms <= rigid_only.rms * np.sqrt(m / (m - 6))
    # the same run told there is no noise goes on and fits below the noise
    fitted = sr.register(case.cloud, rigid=False, noise=0.0, maxiter=150)
    assert fitted.rms < sigma <= stopped.rms, (fitted.rms, est, stopped.rms)
    assert fitted.iterations > 3 * stopped.iterations
    interp = TargetInterpolator(sr.body, case.targets)
    rigid = tre(rigid_only.map(interp), case.targets_true)
    assert tre(stopped.map(interp), case.targets_true).mean < rigid.mean


def test_springs_and_misaligned_case_round_trip(setting, tmp_path):
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=6, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=30)
    path = tmp_path / "case.npz"
    case.save(path)
    again = SparseCase.load(path)
    assert np.array_equal(again.cloud, case.cloud) and again.metadata == case.metadata
    R = case.misalignment[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and not np.allclose(case.misalignment, np.eye(4))
    # ICP undoes most of the misalignment; the springs then reduce the distance
    interp = TargetInterpolator(sr.body, case.targets)
    rigid = sr.rigid_only(case.cloud)
    unaligned = tre(case.targets, case.targets_true).mean
    assert tre(rigid.map(interp), case.targets_true).mean < 0.5 * unaligned
    springs = sr.spring_baseline(case.cloud, stiffness=3.0, max_iterations=4)
    assert springs.rms < rigid.rms
    assert np.array_equal(springs.transform, rigid.transform)


def test_pose_projected_gradient_is_exact(setting):
    """Taylor test of the variable-projection functional (rate 2): by the envelope
    theorem its derivative is the adjoint one at the optimal pose."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=10)
    T = sr.rigid_only(case.cloud).transform
    y = lr.rigid.apply_transform(lr.rigid.invert(T), case.cloud)
    # the pose converged to round-off (the remainders go down to 1e-16 of J ~ 1e-8)
    rf = PoseProjectedFunctional(sr.model, sr.control, lr.Misfit(sr.body, y), case.cloud, T,
                                 icp_options={"rtol": 0.0, "tol": 1e-15, "max_iterations": 60},
                                 reduced_operator=False)
    rng = np.random.default_rng(3)
    c = 20.0 * rng.standard_normal(sr.control.size)  # tractions of tens of Pa
    dc = 1000.0 * rng.standard_normal(sr.control.size)  # second order >> round-off
    f0, g0 = rf.evaluate(c)
    pose0 = rf.pose_of(c)
    hs = 0.1 * 0.5 ** np.arange(4)
    rem = np.array([abs(rf.evaluate(c + h * dc)[0] - f0 - h * (g0 @ dc)) for h in hs])
    rates = np.log(rem[:-1] / rem[1:]) / np.log(2)
    # a wrong gradient, or a pose that is not the optimum, gives rate 1; closest
    # triangles changing (large h) and round-off of the solves (small h) blur the 2
    assert 1.75 <= rates.min() and rates.max() <= 2.5, (rates, rem)
    # the pose is optimal: the ICP of the deformed surface moves it no further
    X = sr.body.input_points[sr.surface_nodes] + rf.surface_displacement(c)
    again = lr.rigid.icp(case.cloud, X, sr.surface_triangles, init=pose0, trim=0.0)
    assert np.abs(again.matrix - pose0).max() < 1e-7


def test_misaligned_clean_case_pose_and_deformation_together(setting):
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=8, coverage=(0.36, 0.44), misalign=True,
                                model=gm)
    interp = TargetInterpolator(sr.body, case.targets)
    rigid = sr.rigid_only(case.cloud)
    res = sr.register(case.cloud, maxiter=150)  # ICP, then the pose projected out
    assert not np.allclose(res.transform, rigid.transform)  # the pose was re-estimated
    assert res.rms < rigid.rms
    e_rigid = tre(rigid.map(interp), case.targets_true).mean
    assert tre(res.map(interp), case.targets_true).mean < e_rigid
    kept = sr.register(case.cloud, maxiter=150, refine_pose=False)
    assert np.array_equal(kept.transform, rigid.transform)
    assert np.allclose(res.positions, lr.rigid.apply_transform(
        res.transform, sr.body.input_points + res.displacement))


def test_view_zones_split_the_boundary():
    points, tets, groups, _ = lr.read_mesh_file(ROOT / "meshes" / "phantom.msh")
    fixed = np.unique(groups["fixed"])
    seen, hidden, view = view_zones(points, tets, fixed, view=(0.0, 1.0, 0.0))
    assert len(seen) + len(hidden) + np.isin(groups["fixed"], fixed).all(axis=1).sum() >= \
        len(groups["matching"]) + len(groups["loaded"])
    assert not np.isin(seen, fixed).any() and not np.isin(hidden, fixed).any()
    assert points[seen].mean(axis=(0, 1))[1] > points[hidden].mean(axis=(0, 1))[1]
    _, _, auto = view_zones(points, tets, fixed)
    assert np.isclose(np.linalg.norm(auto), 1.0)
    body = lr.create_body(points, tets, fixed=fixed, loaded=hidden, matching=seen)
    assert len(input_tetrahedra(body)) == len(tets)


def test_bad_input_is_refused(setting):
    _, _, sr = setting
    with pytest.raises(ValueError, match="tau"):
        sr.register(sr.body.input_points[:50], tau=0.5)
    with pytest.raises(ValueError, match="stiffness"):
        sr.spring_baseline(sr.body.input_points[:50], stiffness=0.0)
    with pytest.raises(ValueError, match="coverage"):
        generate_sparse_case(sr.body, MATERIAL, 0, coverage=(0.5, 0.2))
    with pytest.raises(ValueError, match="10 points"):
        estimate_noise(np.random.default_rng(0).normal(size=(5, 3)))
