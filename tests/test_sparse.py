"""Sparse-data registration end to end: a synthetic case generated on one phantom mesh
and registered on a coarser one; the noise estimate; the noise-aware stop."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT
from scenes import BOX, MATERIALS, make_body, observed_cloud
from test_gradient import taylor_rates

import liverreg as lr
from liverreg.control import SobolevControl
from liverreg.sparse import (
    PoseProjectedFunctional,
    ResidualWhiteness,
    SparseFunctional,
    SparseRegistration,
    estimate_noise,
    seen_thickness,
    view_zones,
)
from liverreg.synthetic import SparseCase, generate_sparse_case, input_tetrahedra
from liverreg.targets import TargetInterpolator, tre

MATERIAL = lr.LinearElastic(20e3, 0.45)


def built_phantom(size: float) -> lr.Body:
    """A phantom remeshed at ``size`` by gmsh."""
    from phantom import load_phantom

    return load_phantom(size)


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


def test_rigid_only_reports_its_rms_distance_for_any_pose(setting):
    """With the pose given (or none), the rigid-only result still has the cloud's RMS
    distance to the surface there; the ICP's fit is at least as close."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=4, coverage=(0.36, 0.44), model=gm)
    none = sr.rigid_only(case.cloud, rigid=False).rms
    given = sr.rigid_only(case.cloud, rigid=np.eye(4)).rms
    fitted = sr.rigid_only(case.cloud).rms
    assert np.isfinite(none) and none > 0 and given == none
    assert fitted <= none


@pytest.mark.parametrize("whiteness", [False, True])
def test_noise_aware_stop_ends_before_fitting_the_noise(setting, whiteness):
    gen, gm, sr = setting
    sigma = 0.001
    case = generate_sparse_case(gen, MATERIAL, seed=5, coverage=(0.28, 0.36), noise=sigma,
                                model=gm)
    est = estimate_noise(case.cloud)
    assert abs(est - sigma) < 0.15 * sigma, est
    stopped = sr.register(case.cloud, rigid=False, whiteness=whiteness)  # noise estimated
    assert stopped.reason.startswith("discrepancy principle"), stopped.reason
    assert stopped.noise_estimated and stopped.noise == pytest.approx(est)
    sigma_eff = np.hypot(est, sr.discretisation_error(case.cloud))
    if not whiteness:
        # the first iterate at the noise level (tau sigma_eff, or the rigid fit's bound)
        assert stopped.discrepancy <= 1.15 * sigma_eff * (1 + 1e-12)
        assert stopped.rms_history[-1] <= stopped.discrepancy
        assert all(r > stopped.discrepancy for r in stopped.rms_history[:-1])
        assert not stopped.whiteness
    else:
        # inside the noise band [sigma_eff / tau, tau sigma_eff] (sigma_eff = the estimate
        # in quadrature with the model's facets), and there either white residuals or at
        # its lower edge: at the noise level, not below it
        assert sigma_eff / 1.15 * (1 - 1e-12) <= stopped.rms <= 1.15 * sigma_eff
        assert "white residuals" in stopped.reason or "lower edge" in stopped.reason
        if "white residuals" in stopped.reason:
            assert stopped.whiteness[-1] <= 2.0
        assert all(z > 2.0 for z in stopped.whiteness[:-1])  # none white before the stop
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
    # stopped by its budget, it says so (it was "4 closest-point updates")
    assert springs.iterations == 4 and springs.reason.endswith("not converged"), springs.reason


def test_spring_tuning_scores_each_stiffness_by_its_target_error(setting):
    gen, gm, sr = setting
    cases = [generate_sparse_case(gen, MATERIAL, seed=s, coverage=(0.36, 0.44), model=gm,
                                  n_targets=30) for s in (21, 22)]
    runs = []
    best, scores = sr.tune_springs(cases, rigid=False, grid=(0.3, 30.0), max_iterations=3,
                                   extend=0, callback=lambda: runs.append(1))
    assert len(runs) == 4 and set(scores) == {0.3, 30.0} and scores[best] == min(
        scores.values())
    # each score is the mean TRE of the baseline run at that stiffness, over the cases
    for k in (0.3, 30.0):
        mean = np.mean([tre(sr.spring_baseline(c.cloud, k, rigid=False, max_iterations=3)
                            .map(TargetInterpolator(sr.body, c.targets)), c.targets_true).mean
                        for c in cases])
        assert np.isclose(scores[k], mean, rtol=1e-10), (k, scores[k], mean)
    # stiffer springs pull the surface closer to the cloud: the scores differ
    assert not np.isclose(scores[0.3], scores[30.0])
    with pytest.raises(ValueError, match="at least one case"):
        sr.tune_springs([])
    with pytest.raises(ValueError, match="increasing"):
        sr.tune_springs(cases, grid=(3.0, 1.0))


def test_spring_tuning_looks_past_an_end_of_the_grid(setting, monkeypatch, caplog):
    """A best at an end of the grid is looked past, at the grid's ratio, until it is
    inside what was tried (or the extensions run out, with a warning): on a baseline
    whose target error is |log10 k - 1| + 0.1 mm, best at k = 10."""
    from types import SimpleNamespace

    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=21, coverage=(0.36, 0.44), model=gm,
                                n_targets=5)

    def fake(cloud, stiffness, **kw):
        off = 1e-3 * (abs(np.log10(stiffness) - 1.0) + 0.1)
        return SimpleNamespace(map=lambda ti: case.targets_true + np.array([off, 0, 0]))

    monkeypatch.setattr(sr, "spring_baseline", fake)
    for grid, extend, tried, best in [
            ((0.01, 0.1), 4, [0.01, 0.1, 1.0, 10.0, 100.0], 10.0),  # upwards, then inside
            ((100.0, 1000.0), 4, [1.0, 10.0, 100.0, 1000.0], 10.0),  # downwards
            ((0.01, 0.1), 2, [0.01, 0.1, 1.0, 10.0], 10.0),  # out of extensions: at the end
            ((1.0, 10.0, 100.0), 4, [1.0, 10.0, 100.0], 10.0),  # inside: nothing more
            ((0.01, 0.1), 0, [0.01, 0.1], 0.1)]:
        caplog.clear()
        k, scores = sr.tune_springs([case], rigid=False, grid=grid, extend=extend)
        assert np.allclose(sorted(scores), tried) and np.isclose(k, best), (grid, scores)
        assert np.isclose(scores[k], 1e-3 * (abs(np.log10(k) - 1.0) + 0.1))
        at_end = not min(scores) < k < max(scores)
        assert at_end == ("at an end" in caplog.text), (grid, caplog.text)


def test_the_spring_grid_scales_with_the_tissue_and_the_point_spacing():
    from liverreg.sparse import SPRING_GRID, point_spacing, spring_grid

    assert np.allclose(spring_grid(20e3, 0.005), SPRING_GRID)
    assert np.allclose(spring_grid(40e3, 0.01), 4 * np.array(SPRING_GRID))
    # points uniform by area at a density rho are 1 / sqrt(rho) apart, on a grid too,
    # turned in space, and duplicates count once
    rng = np.random.default_rng(0)
    rho = 4e4  # per m^2: 5 mm
    xy = rng.uniform(0, 0.3, size=(int(rho * 0.09), 2))
    plane = np.column_stack([xy, np.zeros(len(xy))])
    assert abs(point_spacing(plane) / 0.005 - 1) < 0.05
    g = np.arange(0, 0.2, 0.005)
    grid = np.column_stack([np.repeat(g, len(g)), np.tile(g, len(g)), np.zeros(len(g)**2)])
    c, s_ = np.cos(0.7), np.sin(0.7)
    grid = grid @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]]).T
    assert abs(point_spacing(grid) / 0.005 - 1) < 0.12
    assert point_spacing(np.vstack([grid, grid[::3]])) == point_spacing(grid)
    with pytest.raises(ValueError, match="at least 9 distinct"):
        point_spacing(np.repeat(plane[:5], 3, axis=0))


@pytest.mark.parametrize("weighted", [False, True])
def test_pose_projected_gradient_is_exact(setting, weighted):
    """Taylor test of the variable-projection functional (rate 2): by the envelope
    theorem its derivative is the adjoint one at the optimal pose, which with weights
    is the weighted fit's (a cross-validation fold's held-out points weigh 0)."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=10)
    T = sr.rigid_only(case.cloud).transform
    y = lr.rigid.apply_transform(lr.rigid.invert(T), case.cloud)
    w = None
    if weighted:
        w = np.random.default_rng(4).uniform(0.2, 2.0, len(y))
        w[::5] = 0.0
    # the pose converged to round-off (the remainders go down to 1e-16 of J ~ 1e-8)
    rf = PoseProjectedFunctional(sr.model, sr.control, lr.Misfit(sr.body, y, weights=w),
                                 case.cloud, T,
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
    again = lr.rigid.icp(case.cloud, X, sr.surface_triangles, init=pose0, trim=0.0, weights=w)
    assert np.abs(again.matrix - pose0).max() < 1e-7


def test_pose_projection_keeps_the_weights_and_takes_far_trials(setting):
    """The cloud moved by the fitted pose keeps the user's weights, and a trial load far
    off (which carries the fitted cloud far from the undeformed surface) is a value for
    the line search, not a refused cloud."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=10)
    T = sr.rigid_only(case.cloud).transform
    y = lr.rigid.apply_transform(lr.rigid.invert(T), case.cloud)
    w = np.linspace(0.5, 2.0, len(y))
    rf = PoseProjectedFunctional(sr.model, sr.control, lr.Misfit(sr.body, y, weights=w),
                                 case.cloud, T, reduced_operator=False)
    rf.evaluate(np.zeros(sr.control.size))
    assert np.array_equal(rf.misfit.weights, w)
    far = np.tile([0.0, 0.0, 4e4], sr.control.size // 3)  # 40 kPa: moves the organ by metres
    value, grad = rf.evaluate(far)
    assert np.isfinite(value) and np.all(np.isfinite(grad))
    assert value > 10 * rf.evaluate(np.zeros(sr.control.size))[0]


def same(a, b) -> bool:
    """Equal to round-off: relative 1e-12 of the larger entry."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return bool(np.max(np.abs(a - b)) <= 1e-12 * max(np.max(np.abs(a)), np.max(np.abs(b))))


def test_pose_projected_value_does_not_depend_on_the_evaluation_order(setting):
    """Phi(c) is a function of c: the same whatever was evaluated before (L-BFGS-B's line
    search compares values of different trial points)."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=10)
    T = sr.rigid_only(case.cloud).transform
    y = lr.rigid.apply_transform(lr.rigid.invert(T), case.cloud)

    def fresh():
        return PoseProjectedFunctional(sr.model, sr.control, lr.Misfit(sr.body, y),
                                       case.cloud, T, reduced_operator=False)

    rng = np.random.default_rng(8)
    c1, c2 = (200.0 * rng.standard_normal(sr.control.size) for _ in range(2))
    a = fresh()
    v1, g1 = a.evaluate(c1)
    b = fresh()
    b.evaluate(c2)  # another history: a far-away state first
    w1, h1 = b.evaluate(c1)
    # to round-off (on several ranks the order of the sums depends on the history): a
    # warm start from the last evaluation differed by the ICP's tolerance, 1e-10
    assert same(v1, w1) and same(g1, h1)
    assert same(a.pose_of(c1), b.pose_of(c1))


def test_pose_projected_projections_are_those_of_the_pose_evaluated(setting):
    """`projections(c)` after evaluations elsewhere and a moved ICP start gives the
    misfit's details as c's own evaluation left them (its pose, not a new fit)."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=10)
    T = sr.rigid_only(case.cloud).transform
    y = lr.rigid.apply_transform(lr.rigid.invert(T), case.cloud)
    rf = PoseProjectedFunctional(sr.model, sr.control, lr.Misfit(sr.body, y), case.cloud, T,
                                 reduced_operator=False)
    rng = np.random.default_rng(9)
    c1, c2 = (200.0 * rng.standard_normal(sr.control.size) for _ in range(2))
    rf.evaluate(c1)
    mine = {k: np.copy(v) for k, v in rf.misfit.last.items()}
    pose = rf.pose_of(c1).copy()
    rf.evaluate(c2)
    rf.accept(c2)  # the next ICPs start elsewhere
    assert not np.allclose(rf.misfit.last["projections"], mine["projections"])
    last = rf.projections(c1)
    assert np.array_equal(rf.pose_of(c1), pose)
    for k in ("projections", "triangles", "barycentric"):
        assert np.allclose(last[k], mine[k], rtol=0, atol=1e-12), k


def test_pose_projection_follows_the_accepted_iterates(setting, monkeypatch):
    """After `accept(c)` every ICP starts from the pose at c, and Phi is again a
    function of the control: the same values whatever is evaluated in between."""
    import liverreg.sparse as sparse

    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), misalign=True,
                                model=gm, n_targets=10)
    T = sr.rigid_only(case.cloud).transform
    y = lr.rigid.apply_transform(lr.rigid.invert(T), case.cloud)
    starts = []
    icp = sparse.icp

    def recording_icp(*args, init=None, **kw):
        starts.append(np.array(init))
        return icp(*args, init=init, **kw)

    monkeypatch.setattr(sparse, "icp", recording_icp)

    def fresh():
        return PoseProjectedFunctional(sr.model, sr.control, lr.Misfit(sr.body, y),
                                       case.cloud, T, reduced_operator=False)

    rng = np.random.default_rng(9)
    c1, c2, c3 = (200.0 * rng.standard_normal(sr.control.size) for _ in range(3))
    a = fresh()
    a.evaluate(c1)
    assert np.array_equal(starts[-1], T)  # before any accepted iterate: the initial pose
    a.accept(c1)
    P1 = a.pose_of(c1)
    assert not np.allclose(P1, T)
    v2, g2 = a.evaluate(c2)
    assert np.array_equal(starts[-1], P1)
    b = fresh()
    b.evaluate(c1)
    b.accept(c1)
    b.evaluate(c3)  # another history after the same accepted iterate
    w2, h2 = b.evaluate(c2)
    assert same(v2, w2) and same(g2, h2)


def test_a_registration_that_stops_at_its_start_is_the_rigid_one(setting):
    """A noisy misaligned cloud that the rigid fit already explains to the noise level:
    no elastic step, and the answer is the rigid stage's (not a refit of its pose)."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=10, coverage=(0.28, 0.36), noise=0.001,
                                misalign=True, model=gm, n_targets=10)
    res = sr.register(case.cloud)
    rigid = sr.rigid_only(case.cloud)
    assert res.iterations == 0 and "rigid fit" in res.reason, res.reason
    assert np.array_equal(res.transform, rigid.transform)
    assert np.array_equal(res.positions, rigid.positions)
    assert not res.displacement.any()
    # its misfit and RMS distance are those of that pose (not of the refit's)
    assert res.rms == pytest.approx(rigid.rms, rel=1e-9)
    d = np.sqrt(2 * res.registration.misfit)
    assert d == pytest.approx(rigid.rms, rel=1e-9) and res.registration.history[0].objective == (
        pytest.approx(res.registration.misfit, rel=1e-12))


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


@pytest.mark.parametrize("loss,share", [({"loss": "trimmed", "trim": 0.1}, 20),
                                        ({"loss": "trimmed", "trim": 0.1}, 10),
                                        ({"loss": "huber", "delta": 3e-3}, 20),
                                        ("weights", 20)])
def test_the_noise_stop_counts_the_points_the_loss_fits(setting, loss, share):
    """With outliers left out by the loss (trimmed, Huber's linear part, zero weights),
    the RMS distance the stop compares with the (robust) noise level is that of the
    points fitted: the stop is reached, as on the clean cloud, not the budget (with as
    many outliers as the trim, too: its level is then the noise's own, not its tails')."""
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=5, coverage=(0.28, 0.36), noise=0.001,
                                model=gm, n_targets=10)
    cloud = case.cloud.copy()
    rng = np.random.default_rng(0)
    far = rng.choice(len(cloud), len(cloud) // share, replace=False)
    n = cloud[far] - cloud.mean(axis=0)
    cloud[far] += 0.01 * n / np.linalg.norm(n, axis=1, keepdims=True)  # 1 cm off
    if loss == "weights":
        w = np.ones(len(cloud))
        w[far] = 0.0
        options = {"weights": w}
    else:
        options = loss
    res = sr.register(cloud, rigid=False, noise=0.001, **options)
    assert res.iterations < lr.sparse.MAX_ITERATIONS and "discrepancy principle" in res.reason, (
        res.iterations, res.reason)


@pytest.mark.parametrize("loss,kw", [("trimmed", {"trim": 0.1}), ("trimmed", {"trim": 0.3}),
                                     ("huber", {"delta": 1.5}), ("l2", {})])
def test_the_level_of_noise_over_the_fitted_points(loss, kw):
    # the RMS of |z|, z ~ N(0, 1), over the points the loss fits: the nearest 1 - trim,
    # or those within Huber's delta (sigma = 1)
    z = np.abs(np.random.default_rng(0).standard_normal(400_000))
    if loss == "trimmed":
        z = np.sort(z)[: int(round((1 - kw["trim"]) * len(z)))]
    elif loss == "huber":
        z = z[z <= kw["delta"]]
    expected = np.sqrt(np.mean(z**2))
    assert lr.sparse.fitted_noise_ratio(loss, sigma=1.0, **kw) == pytest.approx(expected,
                                                                                 rel=3e-3)


def test_bad_input_is_refused(setting):
    _, _, sr = setting
    pts = sr.body.input_points[sr.surface_nodes][:50]
    for tau in (0.5, np.nan, np.inf):
        with pytest.raises(ValueError, match="tau"):
            sr.register(pts, tau=tau, rigid=False)
    for noise in (-1e-3, np.nan, np.inf):
        with pytest.raises(ValueError, match="noise must be"):
            sr.register(pts, noise=noise, rigid=False)
    # refused before the rigid stage's work
    align, sr.align = sr.align, None
    try:
        with pytest.raises(ValueError, match="noise must be"):
            sr.register(pts, noise=-1.0)
        with pytest.raises(ValueError, match="huber"):
            sr.register(pts, loss="huber")
        with pytest.raises(ValueError, match="huber"):
            sr.register(pts, loss="huber", delta=1e-3)  # (the pose projection's ICP)
        with pytest.raises(ValueError, match="trim"):
            sr.register(pts, loss="trimmed", trim=1.5)
    finally:
        sr.align = align
    with pytest.raises(lr.CloudError, match="1 point"):
        sr.register(pts[:1], noise=1e-3, rigid=False)
    with pytest.raises(ValueError, match="stiffness"):
        sr.spring_baseline(sr.body.input_points[:50], stiffness=0.0)
    with pytest.raises(ValueError, match="coverage"):
        generate_sparse_case(sr.body, MATERIAL, 0, coverage=(0.5, 0.2))
    with pytest.raises(ValueError, match="n_patches"):
        generate_sparse_case(sr.body, MATERIAL, 0, n_patches=0, model=sr.model)
    # a model of another material (it generated with that one, and recorded this one)
    with pytest.raises(ValueError, match="give the model of this body and material"):
        generate_sparse_case(sr.body, lr.LinearElastic(1e3, 0.3), 0, model=sr.model)
    with pytest.raises(ValueError, match="10 points"):
        estimate_noise(np.random.default_rng(0).normal(size=(5, 3)))
    # a noise in millimetres read as metres: larger than the cloud, any fit "at the noise"
    with pytest.raises(ValueError, match="larger than the cloud itself"):
        sr.register(pts, noise=0.5, rigid=False)
    with pytest.raises(ValueError, match="rigid must be True"):
        sr.register(pts, noise=1e-3, rigid="icp")
    with pytest.raises(TypeError, match=r"unexpected arguments \['nosie'\]"):
        sr.register(pts, nosie=1e-3, rigid=False)
    # lengths in metres: a band in millimetres, or a metre of noise, is refused
    with pytest.raises(ValueError, match="in metres"):
        generate_sparse_case(sr.body, MATERIAL, 0, peak=(5, 15), model=sr.model)
    with pytest.raises(ValueError, match="in metres"):
        generate_sparse_case(sr.body, MATERIAL, 0, noise=1.0, model=sr.model)
    for kw, message in [({"peak": 0.01}, "peak must be a band"), ({"n_targets": -5}, "n_targets"),
                        ({"density": 0}, "density")]:
        with pytest.raises(ValueError, match=message):
            generate_sparse_case(sr.body, MATERIAL, 0, model=sr.model, **kw)
    with pytest.raises(ValueError, match="seed must be an integer"):
        generate_sparse_case(sr.body, MATERIAL, None, model=sr.model)


def test_a_result_and_a_case_round_trip(setting, tmp_path):
    """A SparseResult pickles (without its mesh: map then takes an interpolator); a case
    saved under a name without .npz is loaded by the same name."""
    import pickle

    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=4, coverage=(0.36, 0.44), model=gm)
    case.save(tmp_path / "case1")  # numpy writes case1.npz
    again = lr.SparseCase.load(tmp_path / "case1")
    assert np.array_equal(again.cloud, case.cloud)
    res = sr.register(case.cloud, rigid=False, maxiter=3)
    back = pickle.loads(pickle.dumps(res))
    assert np.array_equal(back.positions, res.positions) and back.reason == res.reason
    with pytest.raises(ValueError, match="TargetInterpolator"):
        back.map(case.targets)
    interp = TargetInterpolator(sr.body, case.targets)
    assert np.array_equal(back.map(interp), res.map(case.targets))
    import copy  # a copy keeps the body: only a pickle drops it

    for again in (copy.copy(res), copy.deepcopy(res)):
        assert np.array_equal(again.map(case.targets), res.map(case.targets))
    # a registration on a model given: its body and material, and no options of its own
    with pytest.raises(ValueError, match="give the model of this body"):
        SparseRegistration(gen, MATERIAL, model=sr.model)
    with pytest.raises(ValueError, match="give the model of this body"):
        SparseRegistration(sr.body, lr.LinearElastic(1e3, 0.3), model=sr.model)
    with pytest.raises(ValueError, match="petsc_options are the given model's"):
        SparseRegistration(sr.body, model=sr.model, petsc_options={"ksp_type": "cg"})
    on = SparseRegistration(sr.body, model=sr.model, reduced_operator=False)
    assert on.model is sr.model and on.material == sr.material
    on.close()  # leaves the model it was given open
    assert np.isfinite(sr.rigid_only(case.cloud, rigid=False).rms)


def test_residual_whiteness_tells_noise_from_a_smooth_misfit():
    rng = np.random.default_rng(11)
    u, v = rng.uniform(-0.05, 0.05, (2, 400))  # a 10 cm patch of a gently curved surface
    cloud = np.column_stack([u, v, 2.0 * (u**2 + v**2)])
    white = ResidualWhiteness(cloud)
    zs = [white.z(rng.normal(0.0, 1e-3, (400, 3))) for _ in range(20)]
    # standardised under independence: mean about 0, spread about 1
    assert abs(np.mean(zs)) < 1.0 and 0.4 < np.std(zs) < 2.0, zs
    assert np.mean(np.array(zs) > 2.0) < 0.2
    # a smooth residual (an unexplained bulge) correlates neighbours, even under noise
    bulge = 1e-3 * np.exp(-(u**2 + v**2) / 0.03**2)[:, None] * np.array([0.0, 0.0, 1.0])
    assert white.z(bulge + rng.normal(0.0, 3e-4, (400, 3))) > 5.0
    assert white.moran(bulge) > 0.5
    with pytest.raises(ValueError, match="2 points"):
        ResidualWhiteness(cloud[:1])


def test_sobolev_control_is_the_h1_inner_product(setting):
    _, _, sr = setting
    length = seen_thickness(sr.body)
    # a slab's thickness: between the smallest extent and the diagonal of the organ
    extent = np.ptp(sr.body.input_points, axis=0)
    assert 0.05 * extent.min() < length < extent.min()
    ctl = SobolevControl(sr.body, length)
    rng = np.random.default_rng(5)
    c = rng.standard_normal(ctl.size)
    z = ctl.to_optimizer(c)
    # the optimiser's Euclidean product is the H1 one: |z|^2 = c^T (M + l^2 K) c
    G = ctl.mass + length**2 * ctl.surface_stiffness
    assert np.isclose(z @ z, c @ (G @ c), rtol=1e-10)
    assert np.allclose(ctl.from_optimizer(z), c, rtol=1e-8, atol=1e-8 * np.abs(c).max())
    g = rng.standard_normal(ctl.size)
    assert np.allclose(G @ ctl.riesz(g), g, atol=1e-8 * np.abs(g).max())
    # a rough control costs far more in H1 than a smooth one of the same L2 norm
    x = sr.body.input_points[ctl.nodes]
    smooth = np.repeat(x[:, 0] - x[:, 0].mean(), 3)
    rough = np.repeat(rng.standard_normal(len(ctl.nodes)), 3)
    ratio = lambda c: (c @ (G @ c)) / (c @ (ctl.mass @ c))  # noqa: E731
    assert ratio(rough) > 5 * ratio(smooth)
    assert np.isinf(ctl.to_optimizer(np.full(ctl.size, -np.inf))).all()
    with pytest.raises(ValueError, match="bounds"):
        ctl.to_optimizer(np.full(ctl.size, 10.0) * np.r_[np.inf, np.ones(ctl.size - 1)])
    with pytest.raises(ValueError, match="length"):
        SobolevControl(sr.body, 0.0)
    # bounds on c are no simple bounds on z = L^T c: refused, not mapped into others
    weights = np.ones(len(ctl.nodes))
    weights[0] = 0.0  # a node that carries nothing: a zero bound
    for spec in ({"bounds": 1e3}, {"bounds": (0.0, np.inf)},
                 {"bounds": None, "zone_weights": weights}):
        with pytest.raises(ValueError, match="no bounds"):
            lr.control_bounds(ctl, **spec)
    lo, hi = lr.control_bounds(ctl, None, np.ones(len(ctl.nodes)))  # no bound: accepted
    assert np.isinf(lo).all() and np.isinf(hi).all()


@pytest.mark.parametrize("material", sorted(MATERIALS))
def test_sobolev_functional_gradient_in_the_optimiser_variable(box_mesh, material):
    """Taylor test (rate 2) of Phi(c(z)) with c = L^-T z and the gradient L^-1 dPhi/dc,
    in the scene of tests/test_gradient.py."""
    body = make_body(box_mesh(*BOX, 0.0125))
    model = lr.ForwardModel(body, MATERIALS[material])
    ctl = SobolevControl(body, seen_thickness(body))
    c_true = ctl.uniform((0.0, 100.0, 400.0))  # a traction (Pa), as for l2
    cloud = observed_cloud(body, model, ctl, c_true)
    rf = SparseFunctional(model, ctl, lr.Misfit(body, cloud))
    rng = np.random.default_rng(1)
    c = 0.5 * c_true + 0.2 * np.abs(c_true).max() * rng.standard_normal(c_true.size)
    dc = np.abs(c_true).max() * rng.standard_normal(c_true.size)
    rates, rem = taylor_rates(rf, ctl.to_optimizer(c), ctl.to_optimizer(dc), 4e-3)
    assert rates.min() >= 1.9, f"rates {rates}, remainders {rem}"


def test_spring_baseline_does_not_depend_on_where_the_body_is(box_mesh):
    """Moving the body and its cloud together moves the answer with them: a spring on a
    triangle with a fixed corner pulls by the gap, whatever the coordinates (the beam's
    top face touches its clamped end)."""
    from scenes import BOX, PATCH

    from liverreg.synthetic import sample_on_triangles

    path = box_mesh(*BOX, 0.0125)
    points, tets, groups, tags = lr.read_mesh_file(path)
    material = lr.LinearElastic(5000.0, 0.45)
    shifted = (0.0, 0.0, 0.0), (1.0, 2.0, -1.5)

    def body(off):
        box = lr.Box(tuple(np.add(PATCH.lower, off)), tuple(np.add(PATCH.upper, off)))
        return lr.create_body(points + off, tets, fixed="left", loaded=box, matching="top",
                              groups=groups, group_tags=tags)

    b0 = body(shifted[0])
    tris = b0.zones["matching"].triangles
    assert np.isin(tris, b0.zones["fixed"].nodes).any(axis=1).sum() > 0
    cloud = sample_on_triangles(points, tris, 300, np.random.default_rng(0)) + [0, 0, 0.002]
    u = [SparseRegistration(body(off), material, reduced_operator=False).spring_baseline(
        cloud + off, stiffness=3.0, rigid=False, max_iterations=3).displacement
        for off in shifted]
    scale = np.abs(u[0]).max()
    assert 0 < scale < 0.01  # a 2 mm lift, no spurious pull
    assert np.allclose(u[1], u[0], rtol=0, atol=1e-6 * scale)


def test_a_registration_destroys_its_petsc_objects(box_mesh):
    """The spring baseline's solver and matrix go with the registration (dropped, in
    serial), or with close() (on any number of ranks, with its model's)."""
    import gc

    from scenes import BOX, PATCH

    from liverreg.synthetic import sample_on_triangles

    body = lr.load_mesh(box_mesh(*BOX, 0.0125), fixed="left", loaded=PATCH, matching="top")
    cloud = sample_on_triangles(body.input_points, body.zones["matching"].triangles, 200,
                                np.random.default_rng(0)) + [0, 0, 0.001]

    def held(sr):
        sr.spring_baseline(cloud, stiffness=3.0, rigid=False, max_iterations=2)
        return [sr._spring_ksp, sr._K, sr.model.ksp]

    with SparseRegistration(body, MATERIAL, reduced_operator=False) as sr:
        objects = held(sr)
    assert all(o.handle == 0 for o in objects)
    with pytest.raises(RuntimeError, match="closed"):
        sr.spring_baseline(cloud, stiffness=3.0, rigid=False)
    with pytest.raises(RuntimeError, match="closed"):  # (nor with a precomputed response)
        sr.register(cloud, rigid=False)
    objects = held(SparseRegistration(body, MATERIAL, reduced_operator=False))
    gc.collect()
    assert all(o.handle == 0 for o in objects)


def test_spring_stiffness_is_the_models(setting):
    """The spring baseline's K (assembled from the model's public parts) is the model's:
    K u = f for the model's solution u of a load f, on the free dofs."""
    _, _, sr = setting
    rng = np.random.default_rng(2)
    f = sr.control.load(sr.control.uniform(rng.normal(size=3) * 50.0))
    u = sr.model.solve(f).x.array[: f.size]
    K = sr._stiffness()
    x, y = K.createVecRight(), K.createVecLeft()
    x.array[:] = u
    K.mult(x, y)
    free = sr.model.free
    assert np.allclose(y.array[free], f[free], atol=1e-9 * np.abs(f).max())
    assert np.allclose(u[~free], 0.0)


def test_spatial_folds_are_compact_balanced_and_deterministic():
    from liverreg.sparse import spatial_folds

    g = np.linspace(0.0, 0.1, 21)
    P = np.column_stack([a.ravel() for a in np.meshgrid(g, g)] + [np.zeros(g.size**2)])
    labels = spatial_folds(P, 4)
    assert np.array_equal(labels, spatial_folds(P, 4))  # no random seed
    assert sorted(set(labels)) == [0, 1, 2, 3]
    counts = np.bincount(labels)
    assert counts.min() > 0.6 * len(P) / 4, counts
    # a k-means fixed point: every point in the patch of its nearest centre, so each patch
    # is a convex (Voronoi) piece of the cloud, not scattered points
    C = np.array([P[labels == j].mean(axis=0) for j in range(4)])
    nearest = np.argmin(np.linalg.norm(P[:, None] - C[None], axis=2), axis=1)
    assert np.array_equal(nearest, labels)
    with pytest.raises(ValueError, match="folds"):
        spatial_folds(P[:3], 4)


@pytest.mark.parametrize("solves", ["direct", "precomputed"])
@pytest.mark.parametrize("refine_pose", [False, True])
def test_cross_validated_stop_predicts_the_held_out_patches(setting, refine_pose, solves,
                                                            request):
    import igl

    from liverreg.sparse import spatial_folds

    gen, gm, sr = setting
    if solves == "precomputed":  # its folds on threads, their paths scored after the run
        sr = request.getfixturevalue("dense")
    case = generate_sparse_case(gen, MATERIAL, seed=5, coverage=(0.28, 0.36), noise=0.001,
                                model=gm)
    y, n = case.cloud, 6
    pose = {"rigid": np.eye(4), "refine_pose": True} if refine_pose else {"rigid": False}
    k, rms = sr.cross_validate(y, refine_pose=refine_pose, maxiter=n)
    assert rms.shape == (n + 1,) and k == int(np.argmin(rms))
    zone = sr.body.zones["matching"].triangles
    P = sr.body.input_points

    def held_out_sq(positions, pts):
        d2, _, _ = igl.point_mesh_squared_distance(pts, positions, zone)
        return float(np.sum(d2))

    if not refine_pose:  # the curve is what it says: held-out distances, first at rest ...
        assert rms[0] == pytest.approx(np.sqrt(held_out_sq(P, y) / len(y)), rel=1e-9)
    # ... then after n iterations of a registration on the other patches (its pose, when
    # refined, followed along the iterates as `register` does)
    labels = spatial_folds(y, 5)
    total = 0.0
    for j in range(5):
        r = sr.register(y[labels != j], noise=0.0, maxiter=n, **pose)
        total += held_out_sq(r.positions, y[labels == j])
    # (on 2 ranks round-off moves the pose-projected paths apart: the ICPs amplify it)
    rel = 1e-6 if sr.body.comm.size == 1 or not refine_pose else 1e-2
    assert rms[n] == pytest.approx(np.sqrt(total / len(y)), rel=rel)
    assert rms[k] < rms[0]  # the elastic stage predicts unseen points better than none
    res = sr.register(y, stop="cv", maxiter=n, **pose)
    assert res.iterations == k and res.reason.startswith("cross-validation"), res.reason
    assert np.allclose(res.cross_validation, rms, rtol=1e-8 if rel < 1e-3 else rel,
                       atol=0)  # (2 ranks: round-off)
    assert res.noise is None and res.discrepancy is None


@pytest.fixture(scope="module")
def dense(setting):
    """The registering mesh of ``setting`` with the precomputed response."""
    return SparseRegistration(setting[2].body, MATERIAL)


def test_held_out_path_on_the_precomputed_response_is_each_iterates_query(setting, dense):
    """The cross-validation scores a fold's held-out patch along its whole path at once
    on a precomputed response (one product): the same squared distances as a query of
    the surface at each control, moved by the model's own displacement."""
    import igl

    gen, gm, _ = setting
    sr = dense
    case = generate_sparse_case(gen, MATERIAL, seed=6, coverage=(0.28, 0.36), noise=0.001,
                                model=gm)
    rf = sr._functional(case.cloud, np.eye(4), False)
    assert rf.dense
    c1 = sr.register(case.cloud, rigid=False, noise=0.0, maxiter=8).control
    rng = np.random.default_rng(0)
    controls = [t * c1 + 0.1 * t * np.abs(c1).max() * rng.standard_normal(c1.shape)
                for t in (0.0, 0.3, 1.0, 4.0, 20.0)]
    points = [case.cloud[rng.choice(len(case.cloud), 40, replace=False)] + 1e-3 * j
              for j in range(len(controls))]  # other points at each control (a pose)
    got = rf.squared_distances_along(controls, points)
    zone = sr.body.zones["matching"].triangles
    for c, y, d2 in zip(controls, points, got, strict=True):
        u = rf.displacement(c).x.array.reshape(-1, 3)  # the whole body's, another product
        X = sr.body.input_points + sr.body.to_input_order(u)
        ref, _, _ = igl.point_mesh_squared_distance(y, X, zone)
        assert np.allclose(d2, ref, rtol=1e-9, atol=1e-18)
    assert rf.squared_distances_along([], []) == []


def test_folds_on_threads_give_the_same_curve_and_leave_the_model_alone(setting, dense,
                                                                       monkeypatch):
    gen, gm, _ = setting
    case = generate_sparse_case(gen, MATERIAL, seed=7, coverage=(0.36, 0.44), noise=0.001,
                                model=gm)
    import liverreg.sparse as lsp

    sr, y = dense, case.cloud
    pools = []

    class Pool(lsp.ThreadPoolExecutor):  # records that the folds did run on threads
        def __init__(self, workers, **kw):
            pools.append(workers)
            super().__init__(workers, **kw)

    monkeypatch.setattr(lsp, "ThreadPoolExecutor", Pool)
    state = sr.model.u.x.array.copy()
    for pose in (False, True):
        one = sr.cross_validate(y, refine_pose=pose, maxiter=6, threads=1)
        many = sr.cross_validate(y, refine_pose=pose, maxiter=6, threads=3)
        assert one[0] == many[0] and np.array_equal(one[1], many[1])
    assert pools == ([3, 3] if sr.body.comm.size == 1 else []), pools
    # the folds formed no displacement: the model's state is the one before
    assert np.array_equal(sr.model.u.x.array, state)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="threads must be"):
            sr.cross_validate(y, maxiter=2, threads=bad)


def test_a_run_without_its_displacement(dense):
    from liverreg.optimize import minimize

    y = dense.body.input_points[dense.surface_nodes[::3]]
    rf = dense._functional(y, np.eye(4), False)
    with pytest.raises(ValueError, match="displacement=True"):
        minimize(rf, maxiter=2, displacement=False)
    res = minimize(rf, maxiter=2, displacement=False, plausibility=False)
    assert res.displacement is None and res.iterations >= 0 and np.isfinite(res.objective)


def test_cross_validated_stop_weighs_points_as_the_fit_does(setting):
    gen, gm, sr = setting
    case = generate_sparse_case(gen, MATERIAL, seed=5, coverage=(0.28, 0.36), noise=0.001,
                                model=gm)
    y = case.cloud
    w = np.ones(len(y))
    w[::4] = 0.0  # a quarter of the points count neither in the fit nor in the score
    k, rms = sr.cross_validate(y, maxiter=4, weights=w)
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(y, sr.body.input_points,
                                               sr.body.zones["matching"].triangles)
    assert rms[0] == pytest.approx(np.sqrt(w @ d2 / w.sum()), rel=1e-9)
    res = sr.register(y, rigid=False, stop="cv", maxiter=4, weights=w)
    assert res.iterations == k
    # a trimmed loss scores each held-out patch trimmed alike: never above the l2 score
    _, trimmed = sr.cross_validate(y, maxiter=4, loss="trimmed", trim=0.2)
    assert trimmed[0] < sr.cross_validate(y, maxiter=1)[1][0]


def test_cross_validated_stop_refuses_bad_input(setting):
    _, _, sr = setting
    y = sr.body.input_points[sr.surface_nodes[:40]]
    with pytest.raises(ValueError, match="stop must be"):
        sr.register(y, stop="gcv")
    with pytest.raises(ValueError, match="folds must be"):
        sr.register(y, stop="cv", folds=1)
    with pytest.raises(ValueError, match="folds must be"):
        sr.register(y, stop="cv", folds=2.0)
    with pytest.raises(ValueError, match="at least 50 points"):
        sr.register(y, stop="cv")
    with pytest.raises(ValueError, match="no noise level"):
        sr.register(y, stop="cv", noise=0.001)
