"""Recovery of a known force from a noise-free cloud, and the admissible set."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import BOX, MATERIALS, make_body, observed_cloud, true_traction

import liverreg as lr


def registration(box_mesh, material, inner_product, fraction=0.8):
    body = make_body(box_mesh(*BOX, 0.0125), matching=lr.Box((-1, -1, BOX[2] - 1e-9),
                                                             (1, 1, BOX[2] + 1e-9)))
    model = lr.ForwardModel(body, MATERIALS[material])
    control = lr.Control(body, inner_product)
    c_true = true_traction(control, (0.0, 150.0, 300.0))
    cloud = observed_cloud(body, model, control, c_true, n_per_triangle=2, fraction=fraction)
    model.solve(control.load(np.zeros(control.size)))  # forget the true state
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud))
    return rf, control.resultant(c_true)


@pytest.mark.parametrize("material,inner_product",
                         [("linear", "l2"), ("linear", "nodal"), ("neohookean", "l2")])
def test_recovers_known_force(box_mesh, material, inner_product):
    rf, f_true = registration(box_mesh, material, inner_product)
    j0 = rf.evaluate(np.zeros(rf.control.size))[0]
    res = lr.minimize(rf, gtol=1e-7, maxiter=500)
    assert res.misfit < 1e-3 * j0, (res.misfit, j0, res.reason)
    err = np.linalg.norm(res.force - f_true) / np.linalg.norm(f_true)
    assert err < 0.02, f"force {res.force} vs {f_true}: {err:.1%} ({res.reason})"
    assert res.displacement.shape == (rf.model.body.n_input, 3)
    assert np.allclose(res.nodal_forces.sum(axis=0), res.force)


def test_bounds_hold_at_every_iterate(box_mesh):
    rf, f_true = registration(box_mesh, "linear", "l2")
    seen = []
    evaluate = rf.evaluate

    def spy(c):
        seen.append(np.array(c))
        return evaluate(c)

    rf.evaluate = spy
    cap = 100.0  # Pa: below the true 300 Pa, so the bound is active
    res = lr.minimize(rf, bounds=cap, maxiter=50)
    seen = np.array(seen)
    assert len(seen) > 3
    assert np.all(np.abs(seen) <= cap * (1 + 1e-12)), np.abs(seen).max()
    assert np.isclose(np.abs(res.control).max(), cap)


def test_warm_start_from_solution_stays_there(box_mesh):
    rf, _ = registration(box_mesh, "linear", "l2")
    first = lr.minimize(rf, gtol=1e-6)
    # the criterion is relative to the first gradient of the run, so at the
    # optimum L-BFGS-B stops on no further decrease instead, after few steps
    again = lr.minimize(rf, c0=first.control, gtol=1e-6)
    assert again.evaluations <= first.evaluations // 3
    assert again.objective <= first.objective * (1 + 1e-9)
    assert np.allclose(again.force, first.force, rtol=1e-3)


def test_failed_forward_solve_at_a_trial_point_is_backtracked(box_mesh):
    rf, _ = registration(box_mesh, "neohookean", "l2")
    model, solve = rf.model, rf.model.solve
    calls = {"n": 0}

    def flaky(load=None):
        calls["n"] += 1
        if calls["n"] == 6:  # the state moves part of the way, then Newton fails
            solve(None if load is None else 0.5 * load)
            model.solves += 1
            raise lr.ConvergenceError("simulated failure")
        return solve(load)

    model.solve = flaky
    res = lr.minimize(rf, gtol=1e-9, maxiter=50)
    # L-BFGS-B was told the point is bad, backtracked, and went on past it
    assert calls["n"] > 7 and res.iterations >= 2 and len(res.history) == res.iterations + 1
    assert any("failed at 1 trial point" in w for w in res.warnings), res.warnings
    model.solve = solve
    fresh = lr.ForwardModel(model.body, model.material)
    expected = fresh.solve(rf.control.load(res.control)).x.array.reshape(-1, 3)
    assert np.allclose(res.displacement, model.body.to_input_order(expected), atol=1e-12)


def test_loaded_zone_inside_fixed_zone_is_refused(box_mesh):
    body = lr.load_mesh(box_mesh(*BOX, 0.0125), fixed="left", loaded="left")
    with pytest.raises(ValueError, match="fixed zone"):
        lr.Control(body, "l2")


def test_zone_weights_scale_and_exclude(box_mesh):
    rf, _ = registration(box_mesh, "linear", "nodal")
    n = len(rf.control.nodes)
    w = np.linspace(0.0, 1.0, n)
    res = lr.minimize(rf, bounds=1e-3, zone_weights=w, maxiter=30)
    c = res.control.reshape(n, 3)
    assert np.all(c[0] == 0.0)  # weight 0: no load at all
    assert np.all(np.abs(c) <= 1e-3 * w[:, None] * (1 + 1e-12))
    lo, hi = lr.control_bounds(rf.control, None, zone_weights=w)
    assert lo[0] == hi[0] == 0.0 and np.isinf(hi[-1])
    with pytest.raises(ValueError, match="zone_weights"):
        lr.control_bounds(rf.control, 1.0, zone_weights=-np.ones(n))
    with pytest.raises(ValueError, match="lower bounds"):
        lr.control_bounds(rf.control, (1.0, -1.0))
    with pytest.raises(ValueError, match="maximal intensity"):
        lr.control_bounds(rf.control, -1.0)


def test_an_iterate_on_a_bound_is_on_it_whatever_the_first_step(box_mesh):
    """With a first step, L-BFGS-B runs in z / sigma: an iterate on its bound hi / sigma
    maps back onto hi, not a rounding inside it, where the projected gradient would keep
    a component the bound holds and the stopping rule would never be met."""
    rf, _ = registration(box_mesh, "linear", "l2")
    ctl = rf.control
    n = ctl.size // 3
    inf = np.inf
    bounds = ([-inf, -inf, -100.0], [inf, inf, 100.0])  # the truth is 300 Pa normal
    hi = ctl.to_optimizer(np.tile([inf, inf, 100.0], n))[2::3]
    # first steps whose sigma rounds some hi / sigma * sigma to inside hi
    steps = [s for s in np.linspace(0.1, 5, 500) if np.sum(s * (hi / s) < hi) >= 2]
    assert steps
    g0 = rf(np.zeros(ctl.size))[1]
    tol = 1e-4 * np.abs(g0).max()
    plain = lr.minimize(rf, bounds=bounds, gtol_abs=tol, norm="inf", maxiter=200)
    for s in steps[:2]:
        res = lr.minimize(rf, bounds=bounds, gtol_abs=tol, norm="inf", maxiter=200,
                          first_step=s)
        assert res.success and res.reason.startswith("projected gradient below"), res.reason
        assert res.iterations < 2 * plain.iterations + 10
        assert np.all(res.control[2::3] == 100.0)  # every normal component held at 100


def test_a_control_or_bound_in_another_layout_is_refused(box_mesh):
    """A (3, n) array has the control's count but would be read component-major: the
    wrong components used, or capped. (size,) and (n, 3) are the layouts."""
    rf, _ = registration(box_mesh, "linear", "l2")
    ctl = rf.control
    n = ctl.size // 3
    c = np.tile([0.0, 0.0, 300.0], n)
    assert np.allclose(ctl.resultant(c.reshape(n, 3)), ctl.resultant(c))
    with pytest.raises(ValueError, match=rf"shape \(3, {n}\)"):
        ctl.resultant(c.reshape(n, 3).T)
    lo, hi = -np.full((n, 3), 1e3), np.full((n, 3), 1e3)
    hi[:, 2] = 50.0
    blo, bhi = lr.control_bounds(ctl, (lo, hi))
    assert np.all(bhi[2::3] == 50.0) and np.all(bhi[0::3] == 1e3)
    with pytest.raises(ValueError, match=rf"a bound has shape \(3, {n}\)"):
        lr.control_bounds(ctl, (lo.T, hi.T))
    # one side unbounded
    blo, bhi = lr.control_bounds(ctl, (None, 5.0))
    assert np.all(np.isinf(blo)) and np.all(bhi == 5.0)
    for value in ([1.0, 2.0], [np.nan, 0, 0]):
        with pytest.raises(ValueError, match="uniform control"):
            ctl.uniform(value)
    with pytest.raises(ValueError, match="moment is about a point"):
        ctl.moment(c, point=(1.0, 2.0))


def test_minimize_refuses_what_it_cannot_run(box_mesh):
    rf, _ = registration(box_mesh, "linear", "l2")
    with pytest.raises(ValueError, match="maxfun"):
        lr.minimize(rf, maxfun=0)
    with pytest.raises(TypeError, match="ReducedFunctional"):
        lr.minimize(rf.model)
    # a callback answers None or the reason it stops the run: True is no reason
    with pytest.raises(TypeError, match=r"returns None \(go on\) or a string"):
        lr.minimize(rf, callback=lambda it: True)
    res = lr.minimize(rf, callback=lambda it: False, maxiter=3)
    assert res.iterations == 3
    with pytest.raises(TypeError, match="liverreg material"):
        lr.ForwardModel(rf.model.body, "linear")
    assert isinstance(lr.material("neo-hookean", 1e3, 0.3), lr.NeoHookean)


def test_layouts_that_cannot_be_misread_are_taken(box_mesh):
    """Rows and columns are read as they are (only a (3, k) block can be read the wrong
    way); a pair of bounds may mix None, numbers and arrays; a falsy callback goes on."""
    rf, _ = registration(box_mesh, "linear", "l2")
    ctl = rf.control
    n = ctl.size // 3
    c = np.tile([0.0, 0.0, 300.0], n)
    for shape in ((ctl.size, 1), (1, ctl.size)):
        assert np.array_equal(ctl.check(c.reshape(shape)), c)
    assert np.allclose(ctl.moment(c, np.zeros((1, 3))), ctl.moment(c))
    top = np.tile([np.inf, np.inf, 100.0], n)
    for hi in ([np.inf, np.inf, 100.0], np.array([[np.inf], [np.inf], [100.0]]), top,
               top.reshape(n, 3), top.reshape(-1, 1)):
        lo, up = lr.control_bounds(ctl, (None, hi))
        assert np.all(np.isinf(lo)) and np.array_equal(up, top)
    lo, up = lr.control_bounds(ctl, (-5.0, top))
    assert np.all(lo == -5.0) and np.array_equal(up, top)
    lo, up = lr.control_bounds(ctl, np.array([-5.0, 5.0]))  # an array pair
    assert np.all(lo == -5.0) and np.all(up == 5.0)
    lo, up = lr.control_bounds(ctl, np.vstack([-top, top]))
    assert np.array_equal(up, top) and np.array_equal(lo, -top)
    for falsy in (False, 0, np.False_):
        res = lr.minimize(rf, maxiter=2, callback=lambda it, v=falsy: v)
        assert res.iterations == 2
