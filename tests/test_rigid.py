"""Rigid ICP: a known motion of a clean partial cloud, outliers, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT
from scipy.spatial.transform import Rotation

from liverreg.mesh import read_mesh_file
from liverreg.rigid import apply_transform, as_transform, compose, icp, invert, kabsch

PHANTOM = ROOT / "meshes" / "phantom.msh"


@pytest.fixture(scope="module")
def surface():
    points, _, groups, _ = read_mesh_file(PHANTOM)
    return points, groups["matching"]


def partial_cloud(points, tris, side=0.02, seed=0):
    """Points on the triangles of the right part (x > side) of the surface."""
    rng = np.random.default_rng(seed)
    sel = tris[points[tris].mean(axis=1)[:, 0] > side]
    w = rng.dirichlet(np.ones(3), size=len(sel))
    return np.einsum("ij,ijk->ik", w, points[sel])


def motion(angle_deg=8.0, axis=(0.3, 0.5, 0.8), shift=(0.01, -0.015, 0.005)):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    return compose(Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix(), shift)


def test_recovers_known_motion_of_clean_partial_cloud(surface):
    points, tris = surface
    T = motion()
    cloud = apply_transform(T, partial_cloud(points, tris))
    res = icp(cloud, points, tris)
    assert res.converged, res.history
    assert np.abs(res.matrix - T).max() < 1e-6, np.abs(res.matrix - T).max()
    assert res.rms < 1e-9
    assert res.inliers.all()


def test_trimming_survives_twenty_percent_outliers(surface):
    points, tris = surface
    T = motion(6.0, (1.0, -0.2, 0.4), (-0.012, 0.008, 0.01))
    cloud = apply_transform(T, partial_cloud(points, tris, seed=1))
    rng = np.random.default_rng(2)
    n_out = len(cloud) // 4  # 20 % of the whole
    lo, hi = cloud.min(axis=0) - 0.03, cloud.max(axis=0) + 0.03
    outliers = rng.uniform(lo, hi, size=(n_out, 3))
    noisy = np.vstack([cloud, outliers])
    for trim in (0.2, "auto"):
        res = icp(noisy, points, tris, trim=trim)
        assert np.abs(res.matrix - T).max() < 1e-6, (trim, np.abs(res.matrix - T).max())
    # without trimming the outliers pull it away
    plain = icp(noisy, points, tris, trim=0.0)
    assert np.abs(plain.matrix - T).max() > 1e-3
    # ... unless they weigh nothing; the other weights change nothing on a clean fit
    w = np.r_[np.random.default_rng(3).uniform(0.5, 2.0, len(cloud)), np.zeros(n_out)]
    weighted = icp(noisy, points, tris, trim=0.0, weights=w)
    assert np.abs(weighted.matrix - T).max() < 1e-6, np.abs(weighted.matrix - T).max()
    assert weighted.rms_all < 1e-9 and not weighted.inliers[len(cloud):].any()
    for bad in (w[:-1], -w, np.r_[w[:2], np.zeros(len(w) - 2)], np.full(len(w), np.nan)):
        with pytest.raises(ValueError, match="weights"):
            icp(noisy, points, tris, weights=bad)


def test_kabsch_and_transform_helpers():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20, 3))
    T = motion(30.0)
    assert np.allclose(kabsch(x, apply_transform(T, x)), T, atol=1e-12)
    assert np.allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    assert np.array_equal(as_transform(None), np.eye(4))
    with pytest.raises(ValueError, match="rigid"):
        as_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="4x4"):
        as_transform(np.eye(3))


def test_bad_input_is_refused(surface):
    points, tris = surface
    with pytest.raises(ValueError, match="cloud"):
        icp(np.zeros((2, 3)), points, tris)
    with pytest.raises(ValueError, match="trim"):
        icp(points[:10], points, tris, trim=1.5)
    with pytest.raises(ValueError, match="method"):
        icp(points[:10], points, tris, method="nope")
    # libigl reads out of bounds (a segmentation fault) on these: refused first
    cloud = points[np.unique(tris)][::10]
    with pytest.raises(ValueError, match=r"triangles must be \(k >= 1, 3\)"):
        icp(cloud, points, tris.T.copy())
    with pytest.raises(ValueError, match=r"triangles must be \(k >= 1, 3\)"):
        icp(cloud, points, np.column_stack([tris, tris[:, 0]]))  # tetrahedra
    with pytest.raises(ValueError, match="index vertices"):
        icp(cloud, points[:100], tris)
    with pytest.raises(ValueError, match="vertices must be"):
        icp(cloud, points.T, tris)
    bad = cloud.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="1 points with NaN"):
        icp(bad, points, tris)
