"""The linearised functional: the tangent's response is the state's derivative, the
linearisation agrees with Phi to first order, its own gradient is exact (Taylor rate 2),
and it knows whether its state is a stable equilibrium."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import BOX, MATERIALS, make_body, observed_cloud, true_traction
from test_gradient import taylor_rates

import liverreg as lr
from liverreg.surrogate import LinearisedFunctional


def _scene(box_mesh, material="neohookean", inner_product="nodal"):
    body = make_body(box_mesh(*BOX, 0.0125))
    model = lr.ForwardModel(body, MATERIALS[material])
    control = lr.Control(body, inner_product)
    c_true = true_traction(control, (0.0, 100.0, 400.0))
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, observed_cloud(
        body, model, control, c_true)))
    return rf, c_true


def _norm(v, comm):
    return np.sqrt(comm.allreduce(float(v.ravel() @ v.ravel())))


@pytest.mark.parametrize("material", ["neohookean", "svk", "linear"])
def test_the_tangent_response_is_the_derivative_of_the_state(box_mesh, material):
    rf, c_true = _scene(box_mesh, material)
    model, control = rf.model, rf.control
    comm = model.body.comm
    rng = np.random.default_rng(3)  # the same direction on every rank
    dc = np.abs(c_true).max() * rng.standard_normal(control.size)
    c = 0.8 * c_true
    n = 3 * model.body.n_owned

    def state(c):
        model.solve(control.load(c))
        return model.u.x.array[:n].copy()

    u0 = state(c)
    X = model.tangent_response(control.B)  # at the state of c
    assert X.shape == (n, control.size)
    dense = model.tangent_response(control.B.toarray())  # the same loads, dense
    assert np.allclose(dense, X, rtol=0, atol=1e-12 * np.abs(X).max())
    if material == "linear":
        assert np.allclose(X, model.sensitivity(control.B.toarray()), rtol=0, atol=1e-14)
    du = X @ dc
    # central differences: error O(h^2), so halving h quarters it (or round-off is hit)
    errs = [_norm((state(c + h * dc) - state(c - h * dc)) / (2 * h) - du, comm)
            / _norm(du, comm) for h in (0.1, 0.05)]
    assert errs[1] < 1e-6 or errs[1] < 0.3 * errs[0], errs
    assert errs[1] < 0.02, errs
    assert np.linalg.norm(u0) > 0
    with pytest.raises(ValueError, match="rows"):
        model.tangent_response(np.ones((n + 3, 2)))


def test_the_linearisation_agrees_with_phi_to_first_order(box_mesh):
    rf, c_true = _scene(box_mesh)
    rng = np.random.default_rng(5)
    c0 = 0.6 * c_true
    lin = LinearisedFunctional(rf, c0)
    v, g = rf.evaluate(c0)
    vl, gl = lin.evaluate(c0)
    assert vl == pytest.approx(v, rel=1e-10)
    assert np.allclose(gl, g, rtol=0, atol=1e-6 * np.abs(g).max())
    # |Phi - Phi_lin| is O(h^2) along any direction
    dc = 0.3 * np.abs(c_true).max() * rng.standard_normal(c0.size)
    gaps = np.array([abs(rf.evaluate(c0 + h * dc)[0] - lin.evaluate(c0 + h * dc)[0])
                     for h in 0.5 ** np.arange(4)])
    rates = np.log2(gaps[:-1] / gaps[1:])
    assert rates.min() > 1.7, (rates, gaps)
    # and its own gradient is exact, in both variables
    rates, rem = taylor_rates(lin.evaluate, c0 + 0.2 * dc, dc, 4e-3)
    assert rates.min() >= 1.9, (rates, rem)
    z, dz = rf.control.to_optimizer(c0), rf.control.to_optimizer(dc)
    rates, rem = taylor_rates(lin, z, dz, 4e-3)
    assert rates.min() >= 1.9, (rates, rem)
    # the linearised state moves the surface as the linearised functional says
    s = lin.surface_displacement(c0 + 0.1 * dc)
    u = lin.displacement(c0 + 0.1 * dc)
    assert np.allclose(rf.misfit.surface_displacement(u.x.array.reshape(-1, 3)), s,
                       rtol=0, atol=1e-12 + 1e-9 * np.abs(s).max())


def test_the_linearisation_knows_whether_its_state_is_stable(box_mesh):
    """MUMPS's symmetric factorisation counts the tangent's negative pivots: a loaded
    neo-Hookean beam is a stable equilibrium; an LU does not tell."""
    rf, c_true = _scene(box_mesh)
    lin = LinearisedFunctional(rf, 0.7 * c_true)
    assert lin.stable is True and rf.model.tangent_stable() is True
    lu = lr.ForwardModel(rf.model.body, rf.model.material, nonlinear_solver="snes-direct")
    rf_lu = lr.ReducedFunctional(lu, rf.control, rf.misfit)
    assert LinearisedFunctional(rf_lu, 0.7 * c_true).stable is None
    # an indefinite tangent (the beam's stiffness with a negative shift) is seen as such
    model = rf.model
    K = model._A
    K.shift(-2.0 * K.norm(0))  # every eigenvalue below zero on the free dofs
    model._factorise(model._J, K)
    assert model.tangent_stable() is False


def test_a_rebased_linearisation_has_phis_value_and_gradient(box_mesh):
    """Carried to another solved state with Phi's gradient there, the linearisation
    agrees with Phi to first order at that state; the one it came from is unchanged."""
    rf, c_true = _scene(box_mesh)
    lin = LinearisedFunctional(rf, 0.5 * c_true)
    c1 = 0.9 * c_true
    v1, g1 = rf.evaluate(c1)
    before = lin.evaluate(c1)
    moved = lin.rebased(c1, g1)
    assert not moved.exact and moved.stable is None and lin.exact
    assert np.array_equal(moved.c0, c1) and np.array_equal(lin.c0, 0.5 * c_true)
    # unchanged, to round-off (the misfit's kept subset may sum in another order)
    assert lin.evaluate(c1)[0] == pytest.approx(before[0], rel=1e-12, abs=0)
    vl, gl = moved.evaluate(c1)
    assert vl == pytest.approx(v1, rel=1e-10)
    assert np.allclose(gl, g1, rtol=0, atol=1e-9 * np.abs(g1).max())
    assert np.abs(before[1] - g1).max() > 1e-3 * np.abs(g1).max()  # the rebase did something
    rng = np.random.default_rng(7)
    dc = 0.3 * np.abs(c_true).max() * rng.standard_normal(c1.size)
    rates, rem = taylor_rates(moved.evaluate, c1, dc, 4e-3)
    assert rates.min() >= 1.9, (rates, rem)
    assert moved.misfit_value(c1) == pytest.approx(rf.misfit_value(c1), rel=1e-10)


def test_a_linearisation_answers_its_last_point_again_while_the_misfit_is_there(box_mesh):
    """L-BFGS-B's callback asks again for the point just evaluated: the linearisation
    answers from its last evaluation (a copy), but not once the misfit has evaluated
    elsewhere or has another cloud, whose projections callers would then read."""
    rf, c_true = _scene(box_mesh)
    lin = LinearisedFunctional(rf, 0.5 * c_true)
    c = 0.7 * c_true
    v, g = lin.evaluate(c)
    n = lin.evaluations
    v2, g2 = lin.evaluate(c)
    assert lin.evaluations == n and v2 == v and np.array_equal(g2, g)
    g2[:] = 0.0
    assert np.array_equal(lin.evaluate(c)[1], g)  # the kept gradient is not the caller's
    projections = rf.misfit.last["projections"].copy()
    rf.evaluate(c_true)  # the misfit's projections are now another state's
    v3, _ = lin.evaluate(c)
    assert lin.evaluations == n + 1 and v3 == pytest.approx(v, rel=1e-12)
    assert np.allclose(rf.misfit.last["projections"], projections, rtol=0, atol=1e-15)
    rf.misfit.set_points(rf.misfit.points + np.array([0.0, 0.0, 1e-3]))  # another cloud
    v4, _ = lin.evaluate(c)
    assert lin.evaluations == n + 2 and v4 != v3


@pytest.mark.parametrize("functional, material", [("reduced", "neohookean"),
                                                   ("reduced", "linear"),
                                                   ("linearised", "neohookean")])
def test_the_projections_at_a_control_are_its_own_after_evaluations_elsewhere(
        box_mesh, functional, material):
    """`projections(c)` gives the misfit's details at c, as a fresh evaluation there
    leaves them, after the functional has answered c from its cache while the misfit
    last evaluated elsewhere; while they are still c's it queries nothing."""
    rf, c_true = _scene(box_mesh, material)
    assert rf.dense == (material == "linear")
    f = rf if functional == "reduced" else LinearisedFunctional(rf, 0.5 * c_true)
    c = 0.7 * c_true
    f.evaluate(c)
    mine = {k: np.copy(v) for k, v in rf.misfit.last.items()}
    queries = dict(rf.misfit.queries)
    assert f.projections(c) is rf.misfit.last  # still c's: nothing is queried
    assert rf.misfit.queries == queries
    f.evaluate(0.2 * c_true)  # elsewhere: the misfit's details are another state's
    assert not np.allclose(rf.misfit.last["projections"], mine["projections"])
    n = f.evaluations
    last = f.projections(c)
    if functional == "reduced":
        assert f.evaluations == n  # c's value came from the cache, its details anew
    for k in ("projections", "triangles", "barycentric", "weights"):
        assert np.allclose(last[k], mine[k], rtol=0, atol=1e-14), k
    queries = dict(rf.misfit.queries)
    assert f.projections(c) is last and rf.misfit.queries == queries  # kept with c now


@pytest.mark.parametrize("material", ["neohookean", "linear"])
def test_a_reduced_functional_answers_for_its_current_cloud_and_regularisation(box_mesh,
                                                                              material):
    """Its cache holds values of one Phi: a cloud set on the misfit itself, or another
    regularisation, gives the new Phi's values, as a fresh functional does."""
    rf, c_true = _scene(box_mesh, material)
    c = 0.7 * c_true
    v0, _ = rf.evaluate(c)
    moved = rf.misfit.points + np.array([0.0, 0.0, 1e-3])
    rf.misfit.set_points(moved)  # not through rf.set_points
    fresh = lr.ReducedFunctional(rf.model, rf.control, lr.Misfit(rf.model.body, moved))
    assert rf.evaluate(c)[0] == pytest.approx(fresh.evaluate(c)[0], rel=1e-12) != v0
    v1 = rf.evaluate(c)[0]
    rf.regularisation = lr.Regularisation(alpha=1e-3)
    r, _ = rf.control.regularisation(rf.regularisation, c)
    assert r > 0 and rf.evaluate(c)[0] == pytest.approx(v1 + r, rel=1e-12)


def test_a_search_on_a_rebased_linearisation_stops_at_a_negative_prediction(box_mesh):
    """A rebased linearisation's linear correction is unbounded below: the tracker's
    search on it stops at the first iterate where it predicts Phi < 0, which Phi
    cannot take."""
    from liverreg.tracking import _impossible_prediction

    rf, c_true = _scene(box_mesh)
    lin = LinearisedFunctional(rf, 0.5 * c_true)
    c1 = 0.9 * c_true
    _, g1 = rf.evaluate(c1)
    # a gradient far from the linearisation's own: the correction then dominates
    moved = lin.rebased(c1, g1 + 1e3 * np.abs(g1).max() * np.sign(g1))
    options = {"c0": c1, "plausibility": False, "bound_checks": False,
               "displacement": False, "maxiter": 50, "gtol_abs": 1e-300}
    free = lr.minimize(moved, **options)
    assert free.objective < 0  # nothing stops it there
    res = lr.minimize(moved, callback=_impossible_prediction, **options)
    assert res.reason == "the linearisation predicts a negative Phi"
    values = [it.objective for it in res.history]
    assert values[-1] < 0 and min(values[:-1]) >= 0
    assert res.iterations < free.iterations, (res.iterations, free.iterations)
