"""Plausibility checks: clouds that cannot be registered, and answers that need a look."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import BOX, make_body, observed_cloud, true_traction

import liverreg as lr
from liverreg.checks import CloudError, deformation_warnings, outlier_warnings


@pytest.fixture(scope="module")
def scene(box_mesh):
    body = make_body(box_mesh(*BOX, 0.0125), matching="top")
    model = lr.ForwardModel(body, lr.LinearElastic(5000.0, 0.45))
    control = lr.Control(body, "l2")
    cloud = observed_cloud(body, model, control, true_traction(control, (0, 0, 200.0)))
    return body, model, control, cloud


def test_bad_clouds_are_refused(scene):
    body, _, _, cloud = scene
    with pytest.raises(CloudError, match="millimetres"):
        lr.Misfit(body, cloud * 1000)
    # no units mismatch: no cloud of this body (it said "inf times the size", after an
    # overflow warning)
    with np.errstate(over="raise"):
        with pytest.raises(CloudError, match="coordinates up to 1e.300 m"):
            lr.Misfit(body, np.vstack([cloud, [1e300, 0.0, 0.0]]))
    with pytest.raises(CloudError, match="far from the matching surface"):
        lr.Misfit(body, cloud + [1.0, 0.0, 0.0])
    with pytest.raises(CloudError, match="1 distinct point"):
        lr.Misfit(body, cloud[:1])
    with pytest.raises(CloudError, match="2 distinct point"):
        lr.Misfit(body, np.vstack([cloud[:2], cloud[:2]]))
    # duplicates are kept, and said; a small patch of the surface is a fine cloud
    mf = lr.Misfit(body, np.vstack([cloud, cloud[:5]]))
    assert "5 duplicated" in mf.warnings[0]
    near = cloud[np.linalg.norm(cloud - cloud[0], axis=1) < 0.03]
    assert len(lr.Misfit(body, near).points) == len(near)


def test_points_on_no_part_of_the_organ(scene):
    """Points beyond twice the body's size from the cloud's middle are on no part of it:
    refused for the l2 loss, which they would pull on, and said as such (not as other
    units, which the spread they add looked like); a robust loss is warned of them, and
    a zero weight leaves them out."""
    body, _, _, cloud = scene
    far = np.vstack([cloud, cloud[:3] + [5.0, 0.0, 0.0]])  # 5 m off a 12 cm box
    size = lr.checks.body_size(body.input_points)
    with pytest.raises(CloudError, match=f"3 of .* points lie more than 2 body sizes "
                                         f"[(]{2e3 * size:.3g} mm[)] .* on no part of the organ"):
        lr.Misfit(body, far)
    mf = lr.Misfit(body, far, loss="trimmed", trim=0.1)
    assert any("on no part of the organ" in w for w in mf.warnings), mf.warnings
    w = np.r_[np.ones(len(cloud)), np.zeros(3)]
    assert not lr.Misfit(body, far, weights=w).warnings
    few = np.zeros(len(far))
    few[:2] = 1.0
    with pytest.raises(CloudError, match="2 distinct point.s. of positive weight"):
        lr.Misfit(body, far, weights=few)


def test_outliers_after_a_fit_are_said(scene):
    """A few points far off the registered surface (beyond 5 noise levels and a triangle
    edge) are said for the l2 loss, with their count; noise alone, a robust loss, or
    a large share of the points off (a failed fit) is said to be that."""
    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(0.0, 1e-3, 2000))
    assert outlier_warnings(d, edge=0.0) == []
    d[:7] = 0.05  # 50 sigma
    (w,) = outlier_warnings(d, edge=0.01)
    # lengths in millimetres, an organ's scale, whatever unit the inputs came in
    assert w.startswith("7 of 2000 points are farther than 10 mm") and "farthest 50 mm" in w
    assert outlier_warnings(d, edge=0.06) == []  # (within a triangle's edge)
    assert outlier_warnings(d, edge=0.0, loss="trimmed") == []
    weights = np.ones(len(d))
    weights[:7] = 0.0
    assert outlier_warnings(d, edge=0.0, weights=weights) == []
    # a large share far off is no set of outliers to remove: a fit that failed
    far = np.r_[np.abs(rng.normal(0.0, 1e-3, 550)), np.full(450, 0.05)]
    (w,) = outlier_warnings(far, edge=0.0)
    assert w.startswith("450 of 1000") and "a fit that did not explain" in w
    assert "remove them" not in w
    # in a registration's warnings: three points 5 cm above the top face
    body, model, control, cloud = scene
    off = cloud.copy()
    off[:3, 2] += 0.05
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, off))
    res = lr.minimize(rf, maxiter=30)
    assert any(x.startswith("3 of") and "outliers" in x for x in res.warnings), res.warnings
    clean = lr.minimize(lr.ReducedFunctional(model, control, lr.Misfit(body, cloud)),
                        maxiter=30)
    assert not any("outliers" in x for x in clean.warnings), clean.warnings


def test_lengths_in_messages():
    from liverreg.checks import format_length

    assert [format_length(x) for x in (0.05, 6.91e-3, 0.9996, 1.6, 1e-7)] == [
        "50 mm", "6.91 mm", "1 m", "1.6 m", "0.0001 mm"]


def test_an_iteration_limit_is_said_in_words(scene):
    body, model, control, cloud = scene
    res = lr.minimize(lr.ReducedFunctional(model, control, lr.Misfit(body, cloud)), maxiter=2,
                      gtol=1e-12)
    assert not res.success
    assert res.reason.startswith("the iteration limit (2) was reached"), res.reason


def test_active_bounds_are_said(scene):
    body, model, control, cloud = scene
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud))
    free = lr.minimize(rf, maxiter=30)
    assert not any("bounds" in w for w in free.warnings)
    capped = lr.minimize(rf, bounds=20.0, maxiter=30)  # the truth is 200 Pa
    assert any("bounds are active" in w for w in capped.warnings), capped.warnings


def test_components_held_at_zero_are_no_active_bound(scene):
    """A node of zone weight 0 carries no load: its control, fixed at 0 whatever the
    gradient, is not the maximal intensity limiting the answer."""
    body, model, control, cloud = scene
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud))
    w = np.ones(len(control.nodes))
    w[:3] = 0.0
    res = lr.minimize(rf, zone_weights=w, maxiter=30)
    assert not any("bounds" in x for x in res.warnings), res.warnings


def test_implausible_deformations_are_said(scene):
    body = scene[0]
    X, tets = body.input_points, body.input_cells
    assert deformation_warnings(X, tets, 1e-4 * X, linear=True) == []
    big = deformation_warnings(X, tets, np.tile([0.1, 0, 0], (len(X), 1)), linear=False)
    assert len(big) == 1 and "largest displacement" in big[0]
    strained = deformation_warnings(X, tets, 0.3 * X, linear=True)
    assert any("100% of the body's volume has a principal strain" in w for w in strained)
    local = 1e-4 * X
    local[body.input_cells[0]] += 0.01 * np.eye(4, 3)  # one cell, hard: a point load
    assert deformation_warnings(X, tets, local, linear=True) == []
    assert not any("principal strain" in w for w in
                   deformation_warnings(X, tets, 0.3 * X, linear=False))
    flipped = X.copy()
    flipped[:, 2] *= -1  # a mirror image: every cell inverted
    inv = deformation_warnings(X, tets, flipped - X, linear=False)
    assert any(f"{len(tets)} of {len(tets)} tetrahedra are inverted" in w for w in inv)
