"""The direct model: Newton's quadratic convergence, load stepping, small-strain limits."""

from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc
from scenes import BOX, MATERIALS, PATCH

import liverreg as lr
from liverreg.forward import WARM_START_RESIDUAL


@pytest.fixture(scope="module")
def beam(box_mesh):
    return lr.load_mesh(box_mesh(*BOX, 0.0125), fixed="left", loaded=PATCH)


def _patch_load(body, traction):
    control = lr.Control(body, "l2")
    return control.load(control.uniform(traction))


def _norm(comm, a):
    return np.sqrt(comm.allreduce(float(a @ a), MPI.SUM))


def newton_step_residuals(model, load, dload, deltas):
    """First Newton residual after a load perturbation delta * dload from equilibrium."""
    out = []
    for d in deltas:
        model.solve(load)  # back to equilibrium under the base load
        model.solve(load + d * dload)
        r = model.residual_history
        out.append((r[0], r[1]))
    return np.array(out)


@pytest.mark.parametrize("name", ["neohookean", "svk"])
def test_newton_converges_quadratically(beam, name):
    # near a solution one Newton step squares the residual: halving the
    # perturbation divides the next residual by 4 (by 2 with an inexact tangent);
    # from the equilibrium itself, not from a secant prediction
    model = lr.ForwardModel(beam, MATERIALS[name], secant_predictor=False)
    load, dload = _patch_load(beam, (0, 0, 1500.0)), _patch_load(beam, (0, 300.0, 300.0))
    r = newton_step_residuals(model, load, dload, [0.08, 0.04, 0.02])
    assert np.allclose(r[:-1, 0] / r[1:, 0], 2.0, rtol=0.05)
    ratios = r[:-1, 1] / r[1:, 1]
    assert np.all(ratios > 3.8), (r, ratios)
    assert model.residual_history[-1] < 1e-9 * model.residual_history[0]


@pytest.mark.parametrize("name", ["neohookean", "svk"])
def test_small_loads_match_linear_to_second_order(beam, name):
    lin = lr.ForwardModel(beam, MATERIALS["linear"])
    nl = lr.ForwardModel(beam, MATERIALS[name])
    diffs = []
    for t in (200.0, 100.0, 50.0):
        load = _patch_load(beam, (0, t / 4, t))
        ul = lin.solve(load).x.array.copy()
        un = nl.solve(load).x.array.copy()
        own = slice(0, 3 * beam.n_owned)
        diffs.append(_norm(beam.comm, un[own] - ul[own]) / _norm(beam.comm, ul[own]))
    # the relative difference is first order in the load: it halves with the load
    ratios = np.array(diffs[:-1]) / np.array(diffs[1:])
    assert np.all((ratios > 1.8) & (ratios < 2.2)), (diffs, ratios)
    assert diffs[-1] < 0.05


def test_load_stepping_rescues_a_large_load(beam):
    big = _patch_load(beam, (0, 0, 8000.0))
    options = {"snes_max_it": 10}
    # in one step, 10 Newton iterations are not enough ...
    with pytest.raises(lr.ConvergenceError):
        lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options=options,
                        max_load_steps=1).solve(big)
    # ... in automatic load steps they are
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options=options)
    model.solve(big)
    ref = lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options={"snes_max_it": 100})
    ref.solve(big)
    assert np.allclose(model.u.x.array, ref.u.x.array, atol=1e-9)


@pytest.mark.parametrize("change", [180.0, 1000.0])
def test_warm_load_steps_rejects_a_load_from_an_equilibrium_in_one_attempt(beam, change):
    # a load 6 % (near: within WARM_START_RESIDUAL in residual) or 33 % (far) from an
    # equilibrium that three Newton iterations cannot reach: the model's load steps get
    # there; warm_load_steps=1 fails at the first attempt either way and leaves the
    # equilibrium, which the next solve starts from
    options = {"snes_max_it": 3}
    base = _patch_load(beam, (0, 0, 3000.0))
    other = _patch_load(beam, (0, 0, 3000.0 + change))
    stepped = lr.ForwardModel(beam, MATERIALS["neohookean"])
    stepped.solve(base)
    u_base = stepped.u.x.array.copy()
    stepped = lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options=options)
    stepped.start_from(u_base, base)
    attempts = stepped.newton_attempts
    stepped.solve(other)
    assert stepped.newton_attempts - attempts > 1  # it needed load steps
    assert stepped.residual_history[-1] <= 1e-9 * _norm(beam.comm, other)
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options=options,
                            warm_load_steps=1)
    model.start_from(u_base, base)
    attempts = model.newton_attempts
    with pytest.raises(lr.ConvergenceError,
                       match="from an equilibrium under load in one step"):
        model.solve(other)
    assert model.newton_attempts - attempts == 1
    assert np.array_equal(model.u.x.array, u_base)
    model.solve(base)  # the state is the equilibrium of base: nothing to do
    assert model.residual_history[0] <= 1e-9 * _norm(beam.comm, base)
    # from rest the load steps stay (the start is not near equilibrium): the large
    # load of test_load_stepping_rescues_a_large_load
    rest = lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options={"snes_max_it": 10},
                           warm_load_steps=1)
    big = _patch_load(beam, (0, 0, 8000.0))
    rest.solve(big)
    assert rest.newton_attempts > 1
    assert rest.residual_history[-1] <= 1e-9 * _norm(beam.comm, big)
    with pytest.raises(ValueError, match="warm_load_steps"):
        lr.ForwardModel(beam, MATERIALS["neohookean"], warm_load_steps=0)


def test_non_convergence_raises_and_keeps_last_state(beam):
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], max_load_steps=2,
                            petsc_options={"snes_max_it": 3})
    model.solve(_patch_load(beam, (0, 0, 1.0)))  # three Newton steps are enough here
    before = model.u.x.array.copy()
    with pytest.raises(lr.ConvergenceError, match="did not converge"):
        model.solve(_patch_load(beam, (0, 0, 20000.0)))
    assert np.array_equal(model.u.x.array, before)


def test_adjoint_is_the_transposed_tangent(beam):
    # <K du, p> = <du, K^T p> with the tangent at a deformed state
    model = lr.ForwardModel(beam, MATERIALS["neohookean"])
    load = _patch_load(beam, (0, 0, 1000.0))
    model.solve(load)
    rng = np.random.default_rng(0)
    rhs = rng.standard_normal(3 * beam.n_owned)
    p = model.adjoint(rhs)
    # finite-difference directional derivative of the state: du = K^{-1} dload
    dload = rng.standard_normal(3 * beam.n_owned) * np.abs(load).max() * 1e-4
    dload[~model.free] = 0
    u0 = model.u.x.array[: 3 * beam.n_owned].copy()
    model.solve(load + dload)
    du = model.u.x.array[: 3 * beam.n_owned] - u0
    lhs = beam.comm.allreduce(float(np.where(model.free, rhs, 0) @ du), MPI.SUM)
    rhs_ = beam.comm.allreduce(float(p @ dload), MPI.SUM)
    assert np.isclose(lhs, rhs_, rtol=1e-3)


@pytest.mark.parametrize("E,nu", [(-1.0, 0.3), (0.0, 0.3), (1.0, 0.5), (1.0, -0.1),
                                  ("1", 0.3)])
def test_material_parameters_are_checked(E, nu):
    with pytest.raises(ValueError):
        lr.NeoHookean(E, nu)
    with pytest.raises(ValueError):
        lr.material("linear", E, nu)


def test_unknown_material_name():
    with pytest.raises(ValueError, match="unknown material"):
        lr.material("rubber", 1.0, 0.3)


def test_forces_in_input_order_and_bad_loads(beam):
    model = lr.ForwardModel(beam, MATERIALS["linear"])
    control = lr.Control(beam, "l2")
    c = control.uniform((0, 0, 100.0))
    u1 = model.solve(control.load(c)).x.array.copy()
    u2 = model.solve_forces(control.nodal_forces(c)).x.array
    assert np.allclose(u1, u2, rtol=1e-12, atol=1e-16)
    with pytest.raises(ValueError, match="solve_forces"):
        model.solve(control.nodal_forces(c))
    with pytest.raises(ValueError, match="owned dof values"):
        model.solve(np.zeros(5))
    bad = control.load(c)
    bad[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        model.solve(bad)
    with pytest.raises(ValueError, match="input node order"):
        model.solve_forces(np.zeros((3, 3)))


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="PETSc's own LU is serial")
def test_failed_factorisation_raises_instead_of_returning_inf(beam):
    # a zero-pivot threshold no pivot passes: PETSc's LU fails every time
    options = {"pc_type": "lu", "pc_factor_mat_solver_type": "petsc",
               "pc_factor_zeropivot": 1e30}
    model = lr.ForwardModel(beam, MATERIALS["linear"], petsc_options=options)
    with pytest.raises(lr.LinearSolveError, match="failed twice"):
        model.solve(_patch_load(beam, (0, 0, 100.0)))


@pytest.mark.parametrize("name,solver", [("linear", "newton"), ("neohookean", "newton"),
                                         ("neohookean", "snes-direct")])
def test_a_mumps_workspace_error_is_retried_with_more_room(beam, name, solver):
    # a workspace relaxation below MUMPS's own estimate: its factorisation fails with
    # INFOG(1) = -9, and the retry with a larger ICNTL(14) solves (the same answer),
    # in the direct solve of a linear model and in the factorisations of Newton, lagged
    # or not (where a failed factorisation used to give inf steps, and Newton diverged
    # at every load step); the adjoint too
    tight = lr.ForwardModel(beam, MATERIALS[name], petsc_options={"mat_mumps_icntl_14": -100},
                            nonlinear_solver=solver)
    ref_model = lr.ForwardModel(beam, MATERIALS[name], nonlinear_solver=solver)
    load = _patch_load(beam, (0, 0, 100.0))
    u = tight.solve(load).x.array.copy()
    ref = ref_model.solve(load).x.array
    assert np.allclose(u, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    rhs = np.linspace(-1.0, 1.0, 3 * beam.n_owned)
    p, p_ref = tight.adjoint(rhs), ref_model.adjoint(rhs)
    assert np.allclose(p, p_ref, rtol=1e-7, atol=1e-9 * np.abs(p_ref).max())


@pytest.mark.parametrize("name", ["neohookean", "svk"])
def test_lagged_newton_matches_direct_newton_and_its_adjoint(beam, name):
    # SNES with a lagged factorisation, GMRES and the energy line search, and
    # SNES with exact factorisations and bt on the residual norm, find the same
    # state and adjoint
    load = _patch_load(beam, (0, 300.0, 1500.0))
    ours = lr.ForwardModel(beam, MATERIALS[name])
    ref = lr.ForwardModel(beam, MATERIALS[name], nonlinear_solver="snes-direct")
    u, u_ref = ours.solve(load).x.array.copy(), ref.solve(load).x.array.copy()
    own = slice(0, 3 * beam.n_owned)
    assert _norm(beam.comm, u[own] - u_ref[own]) <= 1e-9 * _norm(beam.comm, u_ref[own])
    rhs = np.random.default_rng(2).standard_normal(3 * beam.n_owned)
    p, p_ref = ours.adjoint(rhs), ref.adjoint(rhs)
    assert _norm(beam.comm, p - p_ref) <= 1e-8 * _norm(beam.comm, p_ref)
    assert ours.newton_reason.startswith("converged")


def test_nearby_solves_reuse_the_factorisation(beam):
    # warm solves for nearby loads: GMRES on the lagged factorisation, no new one
    # under a threshold never reached, and the answer of a model solving from scratch
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], refactor_iterations=10**6)
    load, dload = _patch_load(beam, (0, 0, 1500.0)), _patch_load(beam, (0, 300.0, 300.0))
    for k in (0, 1):  # from zero, then once nearby: factorisations settle
        model.solve(load + 0.01 * k * dload)
        model.adjoint(np.ones(3 * beam.n_owned))
    before = model.factorisations
    for k in (2, 3, 4):
        model.solve(load + 0.01 * k * dload)
        model.adjoint(np.ones(3 * beam.n_owned))
        assert model.newton_iterations > 0 and model.newton_reason.startswith("converged")
    assert model.factorisations == before, model.factorisations
    assert model.krylov_iterations > 0
    fresh = lr.ForwardModel(beam, MATERIALS["neohookean"])
    fresh.solve(load + 0.04 * dload)
    own = slice(0, 3 * beam.n_owned)
    diff = model.u.x.array[own] - fresh.u.x.array[own]
    assert _norm(beam.comm, diff) <= 1e-9 * _norm(beam.comm, fresh.u.x.array[own])


def test_slow_gmres_triggers_a_refactorisation(beam):
    # a threshold of one GMRES iteration: any solve on a lagged factorisation is
    # slow, so the next solve refactorises
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], refactor_iterations=1)
    model.solve(_patch_load(beam, (0, 0, 1500.0)))
    n = model.factorisations
    model.solve(_patch_load(beam, (0, 0, 1600.0)))
    assert model.factorisations > n


def test_refactorisation_follows_the_rent_or_buy_rule(beam):
    # a lagged factorisation is renewed once the GMRES iterations beyond the first
    # of each solve add up to the threshold: so at least once over a drifting
    # sequence, and at most once per threshold's worth of extra iterations
    ones = np.ones(3 * beam.n_owned)
    load, dload = _patch_load(beam, (0, 0, 1500.0)), _patch_load(beam, (0, 300.0, 300.0))
    for threshold in (8, None, "timed"):
        model = lr.ForwardModel(beam, MATERIALS["neohookean"], refactor_iterations=threshold)
        model.solve(load)
        model.adjoint(ones)
        k0, f0, n0 = model.krylov_iterations, model.factorisations, model.newton_iterations
        for k in range(1, 11):
            model.solve(load + 0.05 * k * dload)
            model.adjoint(ones)
        solves = model.newton_iterations - n0 + 10
        extra = model.krylov_iterations - k0 - solves
        refactors = model.factorisations - f0
        limit = model.refactor_threshold()
        assert 1.0 <= limit < np.inf
        if threshold == "timed":  # the measured cost ratio, which varies as it is measured
            assert 1 <= refactors < solves / 2, (refactors, solves)
        else:
            assert 1 <= refactors <= extra / limit, (refactors, extra, limit)


def _counted_factor_density(model):
    F = model.ksp.getPC().getFactorMatrix()
    return F.getMumpsRinfog(1) / F.getMumpsInfog(20)


def test_default_refactorisation_is_counted_not_timed(beam, monkeypatch):
    # the default threshold comes from MUMPS's analysis of the tangent: the same
    # inputs take the same path and give the same answer however slow the clock
    # says the solver is (a clock that makes every factorisation look 1000 times
    # dearer than an iteration, then cheap, changes the timed rule's path)
    import itertools

    import liverreg.forward as fw

    load, dload = _patch_load(beam, (0, 0, 1500.0)), _patch_load(beam, (0, 300.0, 300.0))
    ones = np.ones(3 * beam.n_owned)

    def run(rule):
        model = lr.ForwardModel(beam, MATERIALS["neohookean"], refactor_iterations=rule)
        for k in range(8):
            model.solve(load + 0.1 * k * dload)
            model.adjoint(ones)
        return model, (model.factorisations, model.krylov_iterations, model.newton_iterations)

    model, counts = run(None)
    density = _counted_factor_density(model)
    expected = fw.REFACTOR_ITERATIONS * (density / fw.REFACTOR_DENSITY) ** (1 / 3)
    assert model.refactor_threshold() == pytest.approx(expected, rel=1e-12)
    timed = run("timed")[1]
    ticks = itertools.count()
    slow = {"t": 0.0}

    def clock():  # alternately a long and a short tick
        slow["t"] += 1000.0 if next(ticks) % 2 else 1e-3
        return slow["t"]

    monkeypatch.setattr(fw.time, "perf_counter", clock)
    assert run(None)[1] == counts
    assert run("timed")[1] != timed, "the timed rule should have followed the clock"


@pytest.mark.parametrize("line_search", ["energy", "basic"])
def test_line_searches_agree(beam, line_search):
    load = _patch_load(beam, (0, 0, 3000.0))
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], line_search=line_search)
    ref = lr.ForwardModel(beam, MATERIALS["neohookean"], nonlinear_solver="snes-direct")
    own = slice(0, 3 * beam.n_owned)
    u = model.solve(load).x.array[own]
    u_ref = ref.solve(load).x.array[own]
    assert _norm(beam.comm, u - u_ref) <= 1e-9 * _norm(beam.comm, u_ref)


@pytest.mark.parametrize("kwargs,match", [
    ({"nonlinear_solver": "picard"}, "nonlinear_solver"),
    ({"line_search": "cp"}, "line_search"),
    ({"refactor_iterations": 0}, "refactor_iterations"),
    ({"refactor_iterations": "counted"}, "refactor_iterations"),
    ({"adjoint_rtol": 0.0}, "adjoint_rtol"),
    ({"petsc_options": {"ksp_type": "preonly"}}, "preonly"),
])
def test_newton_options_are_checked(beam, kwargs, match):
    with pytest.raises(ValueError, match=match):
        lr.ForwardModel(beam, MATERIALS["neohookean"], **kwargs)


def test_solves_start_from_the_nearest_remembered_equilibrium(beam):
    # back near an earlier load after a far one: starting from the earlier
    # equilibrium takes fewer Newton iterations than from the far state, same answer
    near, far = _patch_load(beam, (0, 0, 1000.0)), _patch_load(beam, (0, 600.0, 3000.0))
    counts, states = [], []
    for warm_starts in (8, 0):
        model = lr.ForwardModel(beam, MATERIALS["neohookean"], warm_starts=warm_starts)
        model.solve(near)
        model.solve(far)
        n = model.newton_iterations
        states.append(model.solve(1.01 * near).x.array[: 3 * beam.n_owned].copy())
        counts.append(model.newton_iterations - n)
    assert counts[0] < counts[1], counts
    assert _norm(beam.comm, states[0] - states[1]) <= 1e-9 * _norm(beam.comm, states[1])
    with pytest.raises(ValueError, match="warm_starts"):
        lr.ForwardModel(beam, MATERIALS["neohookean"], warm_starts=-1)


def test_a_solve_from_rest_ignores_the_remembered_equilibria_and_keeps_them(beam):
    # inside from_rest a solve starts from u = 0, not from the remembered equilibrium
    # nearest by load (more Newton iterations than the warm solve, the same answer);
    # after it the memory holds the new equilibrium first and the old ones after it
    near, far = _patch_load(beam, (0, 0, 1000.0)), _patch_load(beam, (0, 600.0, 3000.0))
    counts, states = [], []
    for rest in (True, False):
        model = lr.ForwardModel(beam, MATERIALS["neohookean"])
        model.solve(near)
        model.solve(far)
        before = [load.copy() for load, _ in model._equilibria]
        n = model.newton_iterations
        if rest:
            with model.from_rest():
                model.solve(1.01 * near)
            loads = [load for load, _ in model._equilibria]
            assert np.array_equal(loads[0], model.dead_load + 1.01 * near)
            assert all(np.array_equal(a, b) for a, b in zip(loads[1:], before, strict=False))
        else:
            model.solve(1.01 * near)
        counts.append(model.newton_iterations - n)
        states.append(model.u.x.array[: 3 * beam.n_owned].copy())
    assert counts[0] > counts[1], counts
    assert _norm(beam.comm, states[0] - states[1]) <= 1e-8 * _norm(beam.comm, states[1])


def test_secant_predictor_saves_newton_iterations(beam):
    # loads along a line: the secant predictor through the remembered equilibria
    # starts Newton nearer than the nearest equilibrium does (its first step lands
    # orders of magnitude closer, the tangent step lacking the nonlinear response);
    # no more iterations, and the same answer
    load, dload = _patch_load(beam, (0, 0, 1500.0)), _patch_load(beam, (0, 300.0, 300.0))
    counts, states, predictions, first_step = [], [], [], []
    for predictor in (True, False):
        model = lr.ForwardModel(beam, MATERIALS["neohookean"], secant_predictor=predictor,
                                refactor_iterations=5)
        for k in range(3):
            model.solve(load + 0.1 * k * dload)
        n, p = model.newton_iterations, model.predictions
        states.append(model.solve(load + 0.3 * dload).x.array[: 3 * beam.n_owned].copy())
        counts.append(model.newton_iterations - n)
        predictions.append(model.predictions - p)
        first_step.append(model.residual_history[1])
    assert predictions == [1, 0], predictions
    assert first_step[0] < 1e-2 * first_step[1], first_step
    assert counts[0] <= counts[1], counts
    assert _norm(beam.comm, states[0] - states[1]) <= 1e-9 * _norm(beam.comm, states[1])


def test_energy_line_search_survives_round_off(beam):
    # load changes of 1e-7: Newton's step lowers the energy by ~1e-14 of itself,
    # below the energy's round-off; the line search must still take the full step
    # (energy differences from the residuals), not cut it on noise; from the
    # equilibrium, not a secant prediction (which would need no step at all here)
    model = lr.ForwardModel(beam, MATERIALS["neohookean"], secant_predictor=False)
    load, dload = _patch_load(beam, (0, 0, 1500.0)), _patch_load(beam, (0, 300.0, 300.0))
    model.solve(load)
    for k in range(1, 9):
        n = model.newton_iterations
        model.solve(load + 1e-7 * k * dload)
        assert model.newton_iterations - n == 1, model.residual_history
        assert model.residual_history[-1] < 1e-4 * model.residual_history[0]


def test_stiffness_is_the_tangent_at_rest_and_leaves_the_state(beam):
    # a neo-Hookean body linearises at rest to linear elasticity with the same E, nu
    comm = beam.comm

    def biggest(a):  # over every rank: a rank may hold no loaded or free dof
        return comm.allreduce(float(np.abs(a).max(initial=0.0)), op=MPI.MAX)

    nh = lr.ForwardModel(beam, MATERIALS["neohookean"])
    u = nh.solve(_patch_load(beam, (0, 0, 20.0))).x.array.copy()
    assert biggest(u) > 0
    K = nh.stiffness()
    assert np.array_equal(nh.u.x.array, u)  # the state is kept
    lin = lr.ForwardModel(beam, MATERIALS["linear"])
    KL = lin.stiffness()
    x, y, z = K.createVecRight(), K.createVecLeft(), K.createVecLeft()
    x.array[:] = np.random.default_rng(comm.rank).standard_normal(x.getLocalSize())
    K.mult(x, y)
    KL.mult(x, z)
    assert np.allclose(y.array, z.array, rtol=0, atol=1e-10 * biggest(z.array))
    # and, for the linear model, K u = f on the free dofs
    f = _patch_load(beam, (0, 0, 20.0))
    x.array[:] = lin.solve(f).x.array[: f.size]
    KL.mult(x, z)
    assert np.allclose(z.array[lin.free], f[lin.free], atol=1e-9 * biggest(f))


@pytest.mark.parametrize("name", ["linear", "neohookean"])
def test_a_model_frees_its_petsc_options_when_it_goes(beam, name):
    """The options its solvers read stay in PETSc's (bounded) table while the model
    lives, and go with it, as do its solvers: a process building hundreds of models runs
    out of neither options nor memory."""
    import gc

    model = lr.ForwardModel(beam, MATERIALS[name])
    prefix = model.prefix
    model.solve(_patch_load(beam, (0, 0, 100.0)))

    def mine():
        return [k for k in PETSc.Options().getAll() if k.startswith(prefix)]

    assert mine()
    ksp = model.ksp
    del model
    gc.collect()
    assert not mine()
    if beam.comm.size == 1:  # (on several ranks a destroy is collective: left to PETSc)
        assert ksp.handle == 0  # its solver (and its factorisation) destroyed with it


@pytest.mark.parametrize("name", ["linear", "neohookean"])
def test_close_destroys_the_solvers_on_every_rank(beam, name):
    """What the garbage collector may not do on several ranks, close() does: the model's
    PETSc objects and options go, and a closed model refuses to solve."""
    load = _patch_load(beam, (0, 0, 100.0))
    with lr.ForwardModel(beam, MATERIALS[name]) as model:
        model.solve(load)
        held = [model.ksp, model._A] + ([model.snes] if hasattr(model, "snes") else [])
        prefix = model.prefix
    assert model.closed
    assert all(o.handle == 0 for o in held)
    assert not [k for k in PETSc.Options().getAll() if k.startswith(prefix)]
    for call in (lambda: model.solve(load), lambda: model.adjoint(load), model.stiffness,
                 model.tangent_stable):
        with pytest.raises(RuntimeError, match="closed"):
            call()
    # the state solve() returned is the user's still (its vector dolfinx's)
    assert _norm(beam.comm, model.u.x.array) > 0
    assert lr._compat.petsc_vec(model.u).norm() > 0
    model.close()  # twice: nothing more


def test_a_warm_newton_attempt_is_abandoned_when_its_residual_grows(beam):
    """SNES's convergence test: PETSc's tolerances, and an attempt that starts near
    equilibrium (residual <= WARM_START_RESIDUAL of the load) stopped as diverged once
    its residual exceeds the starting one after the first step; from far (rest) a growing
    residual is let be."""
    model = lr.ForwardModel(beam, MATERIALS["neohookean"])
    load = _patch_load(beam, (0, 0, 1500.0))
    model.solve(load)
    reason = PETSc.SNES.ConvergedReason
    scale, atol = model._eta_scale, model._atol
    assert scale > 0 and atol < 1e-6 * scale
    test = model._converged

    def run(norms):
        return [test(model.snes, k, (0.0, 0.0, f * scale)) for k, f in enumerate(norms)]

    near = 0.5 * WARM_START_RESIDUAL
    assert run([near, 0.5 * near, 0.6 * near]) == [reason.ITERATING] * 3  # still below the start
    assert run([near, 0.5 * near, 1.01 * near])[-1] == reason.DIVERGED_DTOL
    # the first step may raise the residual (the energy falls): not yet a divergence
    assert run([near, 1.5 * near, 0.1 * near]) == [reason.ITERATING] * 3
    assert run([near, 1.5 * near, 1.2 * near])[-1] == reason.DIVERGED_DTOL
    far = 2.0 * WARM_START_RESIDUAL
    assert run([far, 5.0 * far, 0.1 * far]) == [reason.ITERATING] * 3
    assert run([far, 1e-3 * atol / scale])[-1] == reason.CONVERGED_FNORM_ABS
    assert run([far, float("nan")])[-1] == reason.DIVERGED_FNORM_NAN
    # a warm solve that converges is not disturbed: from the equilibrium under a
    # nearby load, the residual falls at every step
    model.solve(1.02 * load)
    r = model.residual_history
    assert r[0] <= WARM_START_RESIDUAL * np.sqrt(beam.comm.allreduce(
        float(load @ load), MPI.SUM)) * 1.02 and np.all(np.diff(r) < 0), r
    assert "converged" in model.newton_reason


def test_the_fixed_dofs_are_counted_as_dolfinx_needs(box_mesh):
    """dolfinx requires a condition's dofs sorted (it counts the owned ones by a binary
    search): with four faces fixed, given in reverse order (on two ranks partitioned
    across them), none of the owned fixed dofs goes uncounted, and none moves."""
    path = box_mesh(*BOX, 0.0125)
    faces = np.unique(np.concatenate([lr.read_mesh_file(path)[2][f].ravel()
                                      for f in ("bottom", "front", "back", "top")]))
    body = lr.load_mesh(path, fixed=faces[::-1].copy())
    model = lr.ForwardModel(body, MATERIALS["linear"])
    dofs, owned = model.bc.dof_indices()
    assert np.all(np.diff(dofs) > 0)
    _, local = body.owned_dofs(body.zones["fixed"].nodes)
    assert owned >= 3 * len(local)  # (dolfinx 0.5 counts its ghosts too)
    u = model.solve_forces(np.full((body.n_input, 3), 1e-3)).x.array.reshape(-1, 3)
    _, fixed = body.local_dofs(body.zones["fixed"].nodes)
    assert np.all(u[fixed] == 0) and np.abs(u).max() > 0


def test_a_failed_solve_of_any_kind_leaves_the_last_equilibrium(beam, monkeypatch):
    """Not only Newton's failure: a factorisation that fails twice (LinearSolveError) or
    an interrupt leaves the state that was solved, so that the adjoint is still its."""
    from liverreg.forward import LinearSolveError

    model = lr.ForwardModel(beam, MATERIALS["neohookean"], refactor_iterations=1)
    load = _patch_load(beam, (0, 0, 300.0))
    model.solve(2 * load)  # remembered: the next solve may start from it
    model.solve(load)
    u, state_load = model.u.x.array.copy(), model._state_load.copy()
    rhs = np.ones(3 * beam.n_owned)
    p = model.adjoint(rhs)
    calls = {"n": 0}
    factorise = model._factorise

    def failing(*ops):
        calls["n"] += 1
        if calls["n"] >= 2:
            raise LinearSolveError("the factorisation failed twice (simulated)")
        factorise(*ops)

    monkeypatch.setattr(model, "_factorise", failing)
    with pytest.raises(LinearSolveError):
        model.solve(2.2 * load)  # (nearest to the remembered 2 x load)
    assert calls["n"] >= 2
    assert np.array_equal(model.u.x.array, u)
    assert np.array_equal(model._state_load, state_load)  # the load u balances
    monkeypatch.undo()
    assert np.allclose(model.adjoint(rhs), p, rtol=1e-6, atol=1e-12 * np.abs(p).max())


def test_bad_options_and_arguments_are_refused(beam):
    with pytest.raises(ValueError, match="max_load_steps"):
        lr.ForwardModel(beam, MATERIALS["neohookean"], max_load_steps=0)
    with pytest.raises(ValueError, match="ksp_max_it: set by the model"):
        lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options={"ksp_max_it": 3})
    with pytest.raises(ValueError, match="ksp_type cg takes no right"):
        lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options={"-ksp_type": "cg"})
    # a command line's leading dash is the same option
    dashed = lr.ForwardModel(beam, MATERIALS["neohookean"], petsc_options={"-snes_max_it": 7})
    assert dashed.snes.getTolerances()[3] == 7
    linear = lr.ForwardModel(beam, MATERIALS["linear"])
    with pytest.raises(ValueError, match="rows"):
        linear.sensitivity(np.zeros(3 * beam.n_owned))


def test_a_load_refused_on_one_rank_is_refused_on_every_rank(beam):
    """(One rank's refusal left the others in the collective solve.)"""
    model = lr.ForwardModel(beam, MATERIALS["linear"])
    load = _patch_load(beam, (0, 0, 100.0))
    if beam.comm.rank == beam.comm.size - 1:
        load[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        model.solve(load)
    model.solve(_patch_load(beam, (0, 0, 100.0)))  # and the model goes on
