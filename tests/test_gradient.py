"""Taylor remainder tests: the adjoint gradient of Phi is exact (rate 2)."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import BOX, MATERIALS, make_body, observed_cloud, true_traction

import liverreg as lr


def taylor_rates(fun, c, dc, h0, n=5):
    """Rates of |Phi(c + h dc) - Phi(c) - h g.dc| over ``n - 1`` halvings of h.

    The closest-point misfit is C^1 but only piecewise C^2: its Hessian jumps when a
    point's closest triangle changes. h0 is kept small enough (0.4 % of the load) that
    the perturbations stay within one such piece, where the rate is exactly 2.
    """
    f0, g0 = fun(c)
    hs = h0 * 0.5 ** np.arange(n)
    rem = np.array([abs(fun(c + h * dc)[0] - f0 - h * (g0 @ dc)) for h in hs])
    return np.log(rem[:-1] / rem[1:]) / np.log(2), rem


def scene(box_mesh, material, inner_product, regularisation=None, reduced_operator="auto"):
    body = make_body(box_mesh(*BOX, 0.0125))
    model = lr.ForwardModel(body, MATERIALS[material])
    control = lr.Control(body, inner_product)
    c_true = true_traction(control, (0.0, 100.0, 400.0))
    cloud = observed_cloud(body, model, control, c_true)
    misfit = lr.Misfit(body, cloud)
    rf = lr.ReducedFunctional(model, control, misfit, regularisation, reduced_operator)
    return rf, c_true


@pytest.mark.parametrize("material", sorted(MATERIALS))
@pytest.mark.parametrize("inner_product", ["l2", "nodal"])
@pytest.mark.parametrize("reg", [None, lr.Regularisation(alpha=1e-6), lr.Regularisation(beta=1e-7)],
                         ids=["noreg", "tikhonov", "gradient"])
def test_taylor(box_mesh, material, inner_product, reg):
    rf, c_true = scene(box_mesh, material, inner_product, reg)
    rng = np.random.default_rng(1)  # the same directions on every rank
    c = 0.5 * c_true + 0.2 * np.abs(c_true).max() * rng.standard_normal(c_true.size)
    dc = np.abs(c_true).max() * rng.standard_normal(c_true.size)
    rates, rem = taylor_rates(rf.evaluate, c, dc, 4e-3)
    assert rates.min() >= 1.9, f"rates {rates}, remainders {rem}"
    # and in the variable L-BFGS-B sees
    z, dz = rf.control.to_optimizer(c), rf.control.to_optimizer(dc)
    rates, rem = taylor_rates(rf, z, dz, 4e-3)
    assert rates.min() >= 1.9, f"optimizer-variable rates {rates}, remainders {rem}"


def test_dense_operator_matches_solves(box_mesh):
    rf_dense, c_true = scene(box_mesh, "linear", "l2", reduced_operator=True)
    rf_solve, _ = scene(box_mesh, "linear", "l2", reduced_operator=False)
    c = 0.7 * c_true
    v1, g1 = rf_dense.evaluate(c)
    v2, g2 = rf_solve.evaluate(c)
    assert np.isclose(v1, v2, rtol=1e-9)
    assert np.allclose(g1, g2, rtol=1e-7, atol=1e-9 * np.abs(g2).max())


def test_auto_precomputes_within_the_memory_budget(box_mesh, monkeypatch):
    """reduced_operator="auto" precomputes a linear model's response only while its
    arrays (3 n_nodes x control size doubles) fit `DENSE_BYTES`, for the reduced
    functional and the sparse registration alike; the response is K^{-1} B, whichever
    way the factor solves its columns."""
    from liverreg import reduced
    from liverreg.sparse import SparseRegistration

    rf, _ = scene(box_mesh, "linear", "l2")
    need = 3 * rf.model.u.function_space.dofmap.index_map.size_global * rf.control.size * 8
    assert rf.dense  # (the box's: well within)
    body = rf.model.body
    for budget, dense in ((need, True), (need - 1, False)):
        monkeypatch.setattr(reduced, "DENSE_BYTES", budget)
        rf2 = lr.ReducedFunctional(rf.model, rf.control, rf.misfit)
        assert rf2.dense is dense
        with SparseRegistration(body, MATERIALS["linear"]) as sr:
            assert sr.dense is dense


@pytest.mark.parametrize("options", [{}, {"ksp_diagonal_scale": None,
                                         "ksp_diagonal_scale_fix": None}])
def test_block_solves_are_the_single_ones(box_mesh, options):
    """sensitivity's columns solved together by the factor are the single
    back-substitutions' (also when the solver scales the system: its factor is then
    of another matrix); non-finite loads are refused."""
    body = make_body(box_mesh(*BOX, 0.0125))
    model = lr.ForwardModel(body, MATERIALS["linear"], petsc_options=options)
    B = lr.Control(body, "l2").B.toarray()
    X = model.sensitivity(B)
    single = np.column_stack([model.sensitivity(B[:, [k]]) for k in range(B.shape[1])])
    assert B.shape[1] > 1 and np.allclose(X, single, rtol=0, atol=1e-12 * np.abs(single).max())
    B[3, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        model.sensitivity(B)


def test_cache_returns_without_solving(box_mesh):
    rf, c_true = scene(box_mesh, "neohookean", "l2")
    v1, g1 = rf.evaluate(c_true * 0.5)
    n = rf.evaluations
    v2, g2 = rf.evaluate(c_true * 0.5)
    assert rf.evaluations == n and v1 == v2 and np.array_equal(g1, g2)


def test_a_control_evaluated_before_is_solved_from_its_own_equilibrium(box_mesh):
    # an accepted iterate asked for again after its cached value is gone (a new cloud,
    # or many trial points since) starts from the equilibrium found there, not from
    # wherever the model is: no Newton iteration, the same state, the same Phi
    rf, c_true = scene(box_mesh, "neohookean", "l2")
    model = rf.model
    c = 0.8 * c_true
    v1, g1 = rf.evaluate(c)
    u1 = model.u.x.array.copy()
    for s in np.linspace(1.2, 1.5, rf._cache_size + 1):  # more than the value cache holds
        rf.evaluate(s * c_true)
    rf.set_points(rf.misfit.points)  # a new cloud: every cached value is dropped
    n = model.newton_iterations
    v2, g2 = rf.evaluate(c)
    assert model.newton_iterations == n, model.newton_iterations - n
    assert np.array_equal(model.u.x.array, u1)
    assert np.isclose(v1, v2, rtol=1e-12) and np.allclose(g1, g2, rtol=1e-9, atol=0)
    # and the displacement of an earlier control is that equilibrium, not a new solve
    rf.evaluate(1.5 * c_true)
    n = model.newton_iterations
    assert np.array_equal(rf.displacement(c).x.array, u1) and model.newton_iterations == n
