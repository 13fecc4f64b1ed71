"""Force tracking over a sequence of clouds: recovery at every step, warm starts, failures."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from mpi4py import MPI
from scenes import BOX, MATERIALS, make_body, observed_cloud, true_traction

import liverreg as lr
from liverreg import tracking
from liverreg.control import SobolevControl, loaded_edge_length
from liverreg.surrogate import LinearisedFunctional

STEPS = 8


def _sequence(box_mesh, material="linear"):
    """A tool pulling harder and turning a little from frame to frame, as a camera sees
    it: the true resultants and the clouds."""
    body = make_body(box_mesh(*BOX, 0.0125), matching=lr.Box((-1, -1, BOX[2] - 1e-9),
                                                             (1, 1, BOX[2] + 1e-9)))
    model = lr.ForwardModel(body, MATERIALS[material])
    control = lr.Control(body, "l2")
    truths, clouds = [], []
    for k in range(STEPS):
        s = 0.6 + 0.4 * k / STEPS
        c = true_traction(control, (60.0 * s * np.cos(s), 60.0 * s * np.sin(s), 200 * s))
        clouds.append(observed_cloud(body, model, control, c, n_per_triangle=2, seed=k))
        truths.append(control.resultant(c))
    model.solve(None)  # forget the last true state
    return model, control, truths, clouds


@pytest.mark.parametrize("material", ["linear", "neohookean"])
def test_tracking_recovers_every_step(box_mesh, material):
    model, control, truths, clouds = _sequence(box_mesh, material)
    tracker = lr.Tracker(model, control, gtol=1e-6)
    steps = tracker.run(clouds, progress=False)
    assert [s.step for s in steps] == list(range(STEPS))
    for s, f in zip(steps, truths, strict=True):
        err = np.linalg.norm(s.force - f) / np.linalg.norm(f)
        assert s.converged and not s.failed, s.reason
        assert err < 0.03, f"step {s.step}: {s.force} vs {f} ({err:.1%}, {s.reason})"
        assert np.allclose(s.nodal_forces.sum(axis=0), s.force)
        assert s.displacement.shape == (model.body.n_input, 3)
        assert s.rms < 1e-3 * BOX[0]
    if material != "linear":
        assert sum(s.newton_iterations for s in steps) > 0


@pytest.mark.parametrize("material", ["linear", "neohookean"])
def test_a_first_cloud_at_rest_does_not_set_the_threshold(box_mesh, material):
    """The camera on before the tool touches: a first cloud of the organ at rest, whose
    gradient at zero is noise, would set a threshold far too small for the pulls; the
    first pull's start raises it, and the pulls are tracked as without that cloud."""
    model, control, truths, clouds = _sequence(box_mesh, material)
    rest = observed_cloud(model.body, model, control, np.zeros(control.size),
                          n_per_triangle=2, seed=99)
    rest += 1e-5 * BOX[0] * np.random.default_rng(5).standard_normal(rest.shape)
    model.solve(None)
    plain = lr.Tracker(lr.ForwardModel(model.body, MATERIALS[material]), control)
    plain.run(clouds, progress=False)
    tracker = lr.Tracker(model, control)
    steps = tracker.run([rest] + clouds, progress=False)[1:]
    assert tracker.tolerance == pytest.approx(plain.tolerance, rel=0.05)
    # and what else a first cloud sets: the objective's scale, the RMS at zero, Newton's
    # tolerance from the first fit (the rest cloud's were 1e7 and 230 times off)
    assert tracker.objective_scale == pytest.approx(plain.objective_scale, rel=1e-6)
    assert tracker.rms0 == pytest.approx(plain.rms0, rel=1e-9)
    assert tracker.model_settings == pytest.approx(plain.model_settings, rel=0.05)
    assert any("stopping threshold" in w for w in steps[0].warnings), steps[0].warnings
    for s, p, f in zip(steps, plain.steps, truths, strict=True):
        assert s.converged, s.reason
        assert not any("stopping threshold" in w for w in s.warnings[1:] + p.warnings)
        assert np.linalg.norm(s.force - p.force) < 0.01 * np.linalg.norm(f), s.step
    state = tracker.state()
    assert state["reference"] == tracker.reference == pytest.approx(
        tracker.tolerance / tracker.gtol)


@pytest.mark.parametrize("material", ["linear", "neohookean"])
def test_a_jump_in_the_force_is_tracked_and_forgotten(box_mesh, material):
    """One frame with a far larger pull (a tool's jerk; its start a hundred times the
    first cloud's gradient): the first cloud showed the deformation, so the threshold
    stays (re-based on the jerk, every later frame stopped earlier); the next frame,
    which the organ at rest fits better than the jerk's estimate, starts from zero, and
    the frames after it are tracked as without the jerk (its estimate, kept as a warm
    start, was 75-110 % off in each)."""
    model, control, truths, clouds = _sequence(box_mesh, material)
    big = true_traction(control, (0.0, 0.0, 200.0 * 12))
    jerk = observed_cloud(model.body, model, control, big, n_per_triangle=2, seed=50)
    model.solve(None)
    tracker = lr.Tracker(model, control)
    steps = tracker.run(clouds[:2] + [jerk] + clouds[2:], progress=False)
    plain = lr.Tracker(lr.ForwardModel(model.body, MATERIALS[material]), control)
    plain.run(clouds, progress=False)
    assert tracker.tolerance == pytest.approx(plain.tolerance, rel=1e-9)
    assert not any("stopping threshold" in w for s in steps for w in s.warnings)
    said = [any("the organ at rest fits this cloud better" in w for w in s.warnings)
            for s in steps]
    assert said == [False, False, False, True] + [False] * (STEPS - 3), said
    for s, p, f in zip(steps[3:], plain.steps[2:], truths[2:], strict=True):
        assert s.converged, s.reason
        assert np.linalg.norm(s.force - p.force) < 0.1 * np.linalg.norm(f), (s.step, s.force)


def test_a_jump_with_outliers_and_a_robust_loss_keeps_the_threshold(box_mesh):
    """What the first cloud showed is read from what the loss fits: with a trimmed loss
    and 5 % of every cloud 2 cm off, the RMS over all points hardly fell in the first
    fit (5.4 to 4.3 mm), which read as a cloud at rest and re-based on the jerk."""
    model, control, truths, clouds = _sequence(box_mesh)
    big = true_traction(control, (0.0, 0.0, 200.0 * 12))
    jerk = observed_cloud(model.body, model, control, big, n_per_triangle=2, seed=50)
    model.solve(None)

    def spoil(c, seed):
        c = c.copy()
        c[np.random.default_rng(seed).choice(len(c), len(c) // 20, replace=False), 2] += 0.02
        return c

    seq = [spoil(c, k) for k, c in enumerate(clouds[:2] + [jerk] + clouds[2:])]
    tracker = lr.Tracker(model, control, loss="trimmed", trim=0.1)
    steps = tracker.run(seq, progress=False)
    assert not any("stopping threshold" in w for s in steps for w in s.warnings)
    plain = lr.Tracker(lr.ForwardModel(model.body, MATERIALS["linear"]), control,
                       loss="trimmed", trim=0.1)
    plain.run(seq[:1], progress=False)
    assert tracker.tolerance == pytest.approx(plain.tolerance, rel=1e-9)


def test_clouds_are_taken_as_they_come(box_mesh):
    """run() takes a generator one cloud at a time, as from a camera that refills one
    buffer: each step registers its own frame (not the last one, eight times), and
    rms0 is the first cloud's RMS distance at zero control, whatever the weights."""
    model, control, truths, clouds = _sequence(box_mesh)
    buf = np.empty_like(clouds[0])
    seen = []

    def camera():
        for k, cloud in enumerate(clouds[:3]):
            buf[:] = cloud
            seen.append(k)
            yield buf

    tracker = lr.Tracker(model, control, gtol=1e-6)
    frames = camera()
    first = tracker.run([next(frames)], progress=False)
    assert seen == [0]  # the generator waits for the next update
    steps = first + tracker.run(frames, progress=False)
    for s, f in zip(steps, truths, strict=False):
        assert np.linalg.norm(s.force - f) < 0.03 * np.linalg.norm(f), s.step
    weighted = lr.Tracker(model, control)
    weighted.update(clouds[0], weights=np.full(len(clouds[0]), 0.01))
    assert weighted.rms0 == pytest.approx(tracker.rms0, rel=1e-12)
    assert tracker.rms0 == pytest.approx(lr.results.rms_distance(
        model.body.input_points, clouds[0], model.body.zones["matching"].triangles), rel=1e-9)


def test_an_h1_control_tracks_a_hyperelastic_body(box_mesh):
    """With the h1 control (its inner product measures the linearised steps' trust
    region, a box in its optimiser's variable, no box in c) a neo-Hookean tracker
    recovers every step as the l2 one does; bounds, which are no simple bounds in
    that variable, are refused when the tracker is built."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    h1 = SobolevControl(model.body)  # at the loaded zone's mesh scale by default
    assert h1.length == loaded_edge_length(model.body)
    assert 0.5 * 0.0125 < h1.length < 2 * 0.0125  # the box mesh's size
    tracker = lr.Tracker(model, h1, gtol=1e-6)
    assert tracker.linearised
    steps = tracker.run(clouds, progress=False)
    for s, f in zip(steps, truths, strict=True):
        err = np.linalg.norm(s.force - f) / np.linalg.norm(f)
        assert s.converged and not s.failed, s.reason
        assert err < 0.03, f"step {s.step}: {s.force} vs {f} ({err:.1%}, {s.reason})"
        assert s.linearised_evaluations > 0
    with pytest.raises(ValueError, match="no bounds"):
        lr.Tracker(model, h1, bounds=1e3)


def _stalled_frame(tracker, clouds, k, monkeypatch):
    """Frames 0..k-1, then frame k with no trial point allowed and L-BFGS-B on Phi
    reporting a stall (the frame ends where its trials have left it): the control
    before frame k, and frame k's step."""
    for cloud in clouds[:k]:
        assert tracker.update(cloud).converged
    before = tracker.current.copy()
    with monkeypatch.context() as m:
        m.setattr(tracking, "MAX_TRIALS", 0)
        m.setattr(tracker, "_finish_on_phi",
                  lambda c, tol: (c, "injected stall", False, 0, []))
        return before, tracker.update(clouds[k])


def test_a_frame_out_of_trial_points_goes_on_from_its_control_smoothed(box_mesh,
                                                                       monkeypatch):
    """A neo-Hookean frame out of trial points goes on from its control smoothed at the
    mesh's scale: the same resultant, a smaller surface gradient, its own equilibrium
    (solved from rest) as the state; the tracking then recovers. With
    smooth_restart=False the frame stays at its control."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    tracker = lr.Tracker(model, control, gtol=1e-6)
    before, bad = _stalled_frame(tracker, clouds, 3, monkeypatch)
    assert not bad.converged and bad.restart and "injected" in bad.reason
    assert "smoothed" in bad.reason, bad.reason
    assert np.array_equal(tracker.current, bad.control)
    assert not np.allclose(bad.control, before)
    assert np.allclose(bad.force, control.resultant(before), rtol=1e-10, atol=0)
    rough = lambda c: c @ (control.surface_stiffness @ c)  # noqa: E731
    assert rough(bad.control) < rough(before)
    fresh = lr.ForwardModel(model.body, model.material)
    u = fresh.solve(control.load(bad.control)).x.array
    assert np.allclose(tracker._current_state, u, rtol=0, atol=1e-6 * np.abs(u).max())
    for k in (4, 5):
        step = tracker.update(clouds[k])
        err = np.linalg.norm(step.force - truths[k]) / np.linalg.norm(truths[k])
        assert step.converged and not step.restart and err < 0.03, (k, err, step.reason)
    plain = lr.Tracker(lr.ForwardModel(model.body, model.material), control, gtol=1e-6,
                       smooth_restart=False)
    kept, same = _stalled_frame(plain, clouds, 3, monkeypatch)
    assert not same.converged and not same.restart
    assert np.array_equal(same.control, kept) and np.array_equal(plain.current, kept)


def test_solves_are_as_accurate_as_the_stopping_rule_needs(box_mesh):
    """A neo-Hookean tracker loosens its model's adjoint tolerance to solve_accuracy *
    gtol and, after the first frame, Newton's to that times rms / (2 rms0); the
    gradient it then computes differs from that of tight solves by far less than the
    stopping threshold."""
    model, control, _, clouds = _sequence(box_mesh, "neohookean")
    accuracy = 1e-2
    tracker = lr.Tracker(model, control, solve_accuracy=accuracy)
    own = (model.load_rtol, model.adjoint_rtol)
    steps = tracker.run(clouds[:3], progress=False)
    wanted = tracker.model_settings
    assert wanted["adjoint_rtol"] == pytest.approx(accuracy * tracker.gtol)
    ratio = steps[0].rms / (2 * tracker.rms0)
    assert 0 < ratio < 1
    assert wanted["load_rtol"] == pytest.approx(accuracy * tracker.gtol * ratio)
    # set during the tracker's solves only: the model is the caller's
    assert (model.load_rtol, model.adjoint_rtol) == own
    assert tracker.state()["first_rms"] == steps[0].rms
    tight = lr.ForwardModel(model.body, model.material)
    exact = lr.ReducedFunctional(tight, control, lr.Misfit(model.body, clouds[2]))
    for s in steps[1:]:
        tracker.rf.set_points(clouds[s.step])
        exact.set_points(clouds[s.step])
        with tracker._settings():
            _, g = tracker.rf.evaluate(s.control)
        _, g_exact = exact.evaluate(s.control)
        assert np.max(np.abs(g - g_exact)) < 0.1 * tracker.tolerance, s.step
    # a model used alone, or a tracker told so, keeps its own tolerances
    alone = lr.ForwardModel(model.body, model.material)
    lr.Tracker(alone, control, solve_accuracy=None).run(clouds[:1], progress=False)
    assert (alone.load_rtol, alone.adjoint_rtol) == (1e-11, 1e-10)
    with pytest.raises(ValueError, match="solve_accuracy"):
        lr.Tracker(alone, control, solve_accuracy=2.0)


def test_a_tracker_leaves_its_model_as_it_was(box_mesh):
    """A second sequence tracked on a model a first tracker used gives what it gives on a
    fresh model: the first tracker's tolerances were set during its own solves only."""
    model, control, _, clouds = _sequence(box_mesh, "neohookean")
    lr.Tracker(model, control, trial_load_steps=2).run(clouds[:3], progress=False)
    assert (model.load_rtol, model.adjoint_rtol, model.warm_load_steps) == (1e-11, 1e-10, None)
    used = lr.Tracker(model, control).run(clouds[3:6], progress=False)
    fresh = lr.Tracker(lr.ForwardModel(model.body, model.material), control)
    for a, b in zip(used, fresh.run(clouds[3:6], progress=False), strict=True):
        assert np.linalg.norm(a.force - b.force) < 1e-6 * np.linalg.norm(b.force), a.step


def test_a_steps_arrays_are_the_callers(box_mesh):
    # a step's control, changed in place, is not the next frame's warm start
    model, control, _, clouds = _sequence(box_mesh)
    plain = lr.Tracker(model, control, moment_point=np.zeros(3)).run(clouds[:2], progress=False)
    point = np.zeros(3)
    tracker = lr.Tracker(model, control, moment_point=point)
    tracker.update(clouds[0]).control[:] *= 100.0
    point += 1.0
    step = tracker.update(clouds[1])
    assert np.allclose(step.force, plain[1].force, rtol=1e-9, atol=0)
    assert np.allclose(step.moment, plain[1].moment, rtol=1e-9, atol=0)


def test_warm_starts_need_far_fewer_evaluations(box_mesh):
    model, control, truths, clouds = _sequence(box_mesh)
    tracker = lr.Tracker(model, control)
    warm = [s.evaluations for s in tracker.run(clouds, progress=False)][1:]
    # the same rule, threshold and first step, each frame from zero
    cold = []
    for cloud in clouds[1:]:
        tracker.rf.set_points(cloud)
        res = lr.minimize(tracker.rf, gtol_abs=tracker.tolerance, norm="inf",
                          memory=control.size, factr=10.0, maxiter=1000,
                          first_step=tracker._first_step(np.zeros(control.size)),
                          objective_scale=tracker.objective_scale)
        cold.append(res.evaluations)
    print("evaluations per frame, warm", warm, "cold", cold)
    assert np.mean(warm) < 0.5 * np.mean(cold), (warm, cold)


@pytest.mark.parametrize("loss, weighted", [("l2", False), ("l2", True), ("huber", False)])
def test_the_gauss_newton_first_step_minimises_the_misfit_along_its_direction(
        box_mesh, loss, weighted):
    """For a linear model the first step is the minimiser of Phi along the steepest
    descent direction, to the closest points' changes: whatever the loss, and with
    weights that leave points out (J divides by all of them)."""
    model, control, truths, clouds = _sequence(box_mesh)
    m = len(clouds[0])
    weights = np.where(np.arange(m) % 2 == 0, 1.0, 0.0) if weighted else None
    extra = {"delta": 2e-4} if loss == "huber" else {}
    tracker = lr.Tracker(model, control, loss=loss, **extra)
    tracker.update(clouds[0], weights=weights)  # sets up the functional
    rf, ctl = tracker.rf, control
    rf.set_points(clouds[1], weights)
    c0 = np.zeros(ctl.size)
    t = tracker._first_step(c0)
    z0 = ctl.to_optimizer(c0)
    _, g = rf(z0)
    dz = -g / np.linalg.norm(g)

    def phi(s):
        return rf(z0 + s * t * dz)[0]

    if loss == "huber":
        assert np.mean(rf.misfit.last["distances"] > 2e-4) > 0.1  # the loss bends
    values = [phi(s) for s in (0.8, 1.0, 1.25)]
    assert values[1] < values[0] and values[1] < values[2], values


def _failing_frame(tracker, clouds, k, monkeypatch):
    """Frames 0..k-1, then frame k with every solve failing, then frame k+1 with
    solves working again: the last good control before frame k, and the two steps."""
    for cloud in clouds[:k]:
        tracker.update(cloud)
    good = tracker.current.copy()

    def broken(*args, **kwargs):
        raise lr.ConvergenceError("Newton did not converge (injected)")

    with monkeypatch.context() as m:
        m.setattr(tracker.model, "solve", broken)
        bad = tracker.update(clouds[k])
        current = tracker.current.copy()
    return good, bad, current, tracker.update(clouds[k + 1])


def test_a_failed_step_is_reported_and_the_next_recovers(box_mesh, monkeypatch):
    model, control, truths, clouds = _sequence(box_mesh)
    tracker = lr.Tracker(model, control, gtol=1e-6, reduced_operator=False)
    good, failed, current, nxt = _failing_frame(tracker, clouds, 4, monkeypatch)
    assert failed.failed and not failed.converged and "injected" in failed.error
    assert np.all(np.isnan(failed.force)) and np.all(np.isnan(failed.displacement))
    assert np.array_equal(current, good)  # the last good control is kept
    err = np.linalg.norm(nxt.force - truths[5]) / np.linalg.norm(truths[5])
    assert not nxt.failed and nxt.converged and err < 0.03, (nxt.reason, err)
    assert len(tracker.steps) == 6


def test_trial_solves_take_the_trackers_load_steps_and_the_model_keeps_its_own(
        box_mesh, monkeypatch):
    model, control, truths, clouds = _sequence(box_mesh)
    model.warm_load_steps = 5  # the user's setting
    seen, solve = [], model.solve

    def spy(*args, **kwargs):
        seen.append(model.warm_load_steps)
        return solve(*args, **kwargs)

    monkeypatch.setattr(model, "solve", spy)
    tracker = lr.Tracker(model, control, reduced_operator=False, trial_load_steps=1)
    tracker.update(clouds[0])
    assert seen and set(seen) == {1}
    assert model.warm_load_steps == 5

    def broken(*args, **kwargs):
        seen.append(model.warm_load_steps)
        raise lr.ConvergenceError("Newton did not converge (injected)")

    seen.clear()
    monkeypatch.setattr(model, "solve", broken)
    assert tracker.update(clouds[1]).failed
    assert seen and set(seen) == {1} and model.warm_load_steps == 5
    seen.clear()
    monkeypatch.setattr(model, "solve", spy)
    lr.Tracker(model, control, reduced_operator=False).update(clouds[0])  # the default
    assert seen and set(seen) == {1} and model.warm_load_steps == 5
    seen.clear()
    lr.Tracker(model, control, reduced_operator=False, trial_load_steps=None).update(clouds[0])
    assert seen and set(seen) == {5}  # the model's own
    with pytest.raises(ValueError, match="trial_load_steps"):
        lr.Tracker(model, control, trial_load_steps=0)


def test_a_first_cloud_that_cannot_be_evaluated_leaves_the_tracker_unset(box_mesh,
                                                                         monkeypatch):
    """The first cloud's evaluation at zero control sets the sequence's threshold: when
    it fails, the error is raised and the next cloud sets the sequence up again (not a
    functional without a threshold, run by another rule)."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    solve = model.solve

    def broken(*args, **kwargs):
        monkeypatch.setattr(model, "solve", solve)  # once
        raise lr.ConvergenceError("Newton did not converge (injected)")

    monkeypatch.setattr(model, "solve", broken)
    tracker = lr.Tracker(model, control, reduced_operator=False)
    with pytest.raises(lr.ConvergenceError, match="injected"):
        tracker.update(clouds[0])
    assert tracker.rf is None and tracker.tolerance is None and not tracker.steps
    step = tracker.update(clouds[0])
    assert tracker.tolerance is not None and tracker.tolerance > 0
    assert step.converged and step.reason.startswith("projected gradient below"), step.reason
    assert "(0.0005 x the reference: the first cloud's projected gradient" in step.reason
    assert step.step == 0


@pytest.mark.parametrize("linearised", [True, False])
def test_each_steps_displacement_is_its_controls(box_mesh, linearised):
    """A step's displacement is the model's state at the step's control, whichever
    way the frame was minimised (a linear model's precomputed operator puts no state
    in the model by itself)."""
    model, control, truths, clouds = _sequence(box_mesh)
    tracker = lr.Tracker(model, control, gtol=1e-6, linearised=linearised)
    for cloud in clouds[:2]:
        step = tracker.update(cloud)
        assert step.converged, step.reason
        ref = lr.ForwardModel(model.body, model.material)
        ref.solve(control.load(step.control))
        u = model.body.to_input_order(ref.u.x.array[: 3 * model.body.n_owned].reshape(-1, 3))
        scale = np.abs(u).max()
        assert scale > 0
        assert np.allclose(step.displacement, u, rtol=0, atol=1e-8 * scale)


def test_linearised_tracking_needs_fewer_solves_for_the_same_forces(box_mesh):
    """A neo-Hookean tracker minimises on linearisations between nonlinear solves
    ("auto"); told not to, it runs L-BFGS-B on Phi itself. Both stop by the same rule on
    Phi's gradient and recover every step; the linearised one evaluates Phi far fewer
    times."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    n = 4
    lin = lr.Tracker(model, control, gtol=1e-6)
    assert lin.linearised
    a = lin.run(clouds[:n], progress=False)
    plain_model = lr.ForwardModel(model.body, model.material)
    plain = lr.Tracker(plain_model, control, gtol=1e-6, linearised=False)
    b = plain.run(clouds[:n], progress=False)
    assert lin.tolerance == pytest.approx(plain.tolerance, rel=1e-6)
    for s, t, f in zip(a, b, truths, strict=False):
        assert s.converged and t.converged, (s.reason, t.reason)
        for step in (s, t):
            err = np.linalg.norm(step.force - f) / np.linalg.norm(f)
            assert err < 0.03, (step.step, err, step.reason)
        # the reported state is the model's at the control, not a linearised one
        plain_model.solve(control.load(s.control))
        u = model.body.to_input_order(plain_model.u.x.array.reshape(-1, 3))
        assert np.allclose(s.displacement, u, rtol=0, atol=1e-6 * np.abs(u).max())
        assert s.linearised_evaluations > 0 and t.linearised_evaluations == 0
    assert a[0].linearisations >= 1
    # evaluations of Phi: a nonlinear solve and an adjoint each
    linearised = sum(s.evaluations for s in a[1:])
    on_phi = sum(s.evaluations for s in b[1:])
    print("evaluations of Phi per update, linearised", linearised / (n - 1), "on Phi",
          on_phi / (n - 1))
    assert linearised < 0.5 * on_phi, (linearised, on_phi)
    with pytest.raises(ValueError, match="linearised"):
        lr.Tracker(model, control, linearised="yes")
    assert not lr.Tracker(lr.ForwardModel(model.body, MATERIALS["linear"]), control).linearised


def test_a_search_on_a_linearisation_runs_at_most_n_iterations(box_mesh, monkeypatch):
    """L-BFGS-B on a linearisation gets at most n iterations, n the control's size (a
    full-memory quasi-Newton method minimises a quadratic in about n; beyond them the
    closest points' kinks set its pace), and the frames still meet the rule on Phi."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    runs, minimize = [], tracking.minimize

    def recording(rf, **kw):
        res = minimize(rf, **kw)
        if isinstance(rf, LinearisedFunctional):
            runs.append((kw["maxiter"], res.iterations))
        return res

    monkeypatch.setattr(tracking, "minimize", recording)
    tracker = lr.Tracker(model, control, gtol=1e-6)
    assert control.size < tracker.maxiter  # (else the cap would be the tracker's own)
    steps = tracker.run(clouds[:3], progress=False)
    assert runs and all(s.converged for s in steps), [s.reason for s in steps]
    assert all(m == control.size and it <= control.size for m, it in runs), runs


@pytest.mark.parametrize("where", ["trials", "on Phi"])
def test_a_frames_failed_solves_are_in_its_warnings(box_mesh, monkeypatch, where):
    """The solves that failed at the trial points of a frame that did not converge, and
    in the line search of the L-BFGS-B run on Phi that finishes a frame, are in the
    step's warnings, not only in the log (a live user reads the steps); a trial the
    trust region stepped back from in a frame that converged is not."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    tracker = lr.Tracker(model, control, gtol=1e-6, smooth_restart=False)
    tracker.update(clouds[0])
    start, evaluate, failures = tracker.current.copy(), tracker.rf.evaluate, []
    limit = {"failures": 1}

    def failing(c):  # the first solves away from the frame's start fail
        if len(failures) < limit["failures"] and not np.array_equal(c, start):
            failures.append(c.copy())
            raise lr.ConvergenceError("Newton did not converge (injected)")
        return evaluate(c)

    monkeypatch.setattr(tracker.rf, "evaluate", failing)
    if where == "on Phi":
        monkeypatch.setattr(tracking, "MAX_TRIALS", 0)  # straight to L-BFGS-B on Phi
        step = tracker.update(clouds[STEPS - 1])
        assert "finished on Phi" in step.reason, step.reason
        said = [w for w in step.warnings if "1 trial point(s) of the line search" in w]
    else:
        step = tracker.update(clouds[2])
        assert failures and step.converged, step.reason
        assert not any("trial points" in w for w in step.warnings), step.warnings
        # every solve of the next frame fails but its start's: it ends not converged
        start[:], failures[:], limit["failures"] = tracker.current, [], 10**6
        step = tracker.update(clouds[STEPS - 1])
        assert not step.converged and not step.failed, step.reason
        said = [w for w in step.warnings if "of this frame's trial points" in w]
    assert failures and len(said) == 1 and "injected" in said[0], step.warnings
    if where == "on Phi":
        err = np.linalg.norm(step.force - truths[-1]) / np.linalg.norm(truths[-1])
        assert err < 0.03, (err, step.reason)


def test_a_linearised_step_whose_solves_fail_keeps_the_last_good_control(box_mesh,
                                                                          monkeypatch):
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    tracker = lr.Tracker(model, control, gtol=1e-6)
    good, bad, current, nxt = _failing_frame(tracker, clouds, 3, monkeypatch)
    assert not bad.converged and "injected" in (bad.error or bad.reason), bad.reason
    assert np.array_equal(current, good)
    if not bad.failed:  # stopped at the last iterate: the last good control's force
        assert np.allclose(bad.force, control.resultant(good))
    err = np.linalg.norm(nxt.force - truths[4]) / np.linalg.norm(truths[4])
    assert not nxt.failed and nxt.converged and err < 0.03, (nxt.reason, err)


def test_a_frame_solving_again_at_the_last_good_control_starts_from_its_state(
        box_mesh, monkeypatch):
    # a failed frame can leave the model's memory full of other states and no
    # linearisation at the last good control: the next frame solves there again,
    # from that control's own equilibrium (no Newton iteration), not from the
    # nearest remembered state by load (from which Newton may fail every frame)
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    tracker = lr.Tracker(model, control, gtol=1e-6)
    for cloud in clouds[:3]:
        tracker.update(cloud)
    good = tracker.current.copy()
    for s in np.linspace(1.3, 1.6, model.warm_starts):
        model.solve(control.load(s * good))  # the memory: states of other loads
    tracker._lin = None  # as a frame that failed after linearising elsewhere leaves it
    tracker.rf._states.clear()  # and with the functional's kept equilibria gone
    solve, first = model.solve, []

    def counting(load=None):
        n = model.newton_iterations
        try:
            return solve(load)
        finally:
            first.append((model.newton_iterations - n, load))

    monkeypatch.setattr(model, "solve", counting)
    nxt = tracker.update(clouds[3])
    iterations, load = first[0]
    assert np.allclose(load, control.load(good), rtol=0, atol=1e-14)
    assert iterations == 0, iterations
    err = np.linalg.norm(nxt.force - truths[3]) / np.linalg.norm(truths[3])
    assert nxt.converged and err < 0.03, (nxt.reason, err)


@pytest.mark.parametrize("where", ["linearisation", "finish"])
def test_a_frame_whose_last_iterate_cannot_be_solved_again_ends_at_its_start(
        box_mesh, monkeypatch, where):
    # L-BFGS-B on Phi finishes a frame; if the linearisation at its answer cannot be
    # built (the solve fails there), the frame ends at its starting control, whose
    # state is known: a step that is not converged, never a failed one or a wrong state
    import liverreg.tracking as tracking

    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    # no trial point allowed: straight to L-BFGS-B on Phi, without the smoothed restart
    tracker = lr.Tracker(model, control, gtol=1e-6, smooth_restart=False)
    for cloud in clouds[:3]:
        tracker.update(cloud)
    start = tracker.current.copy()
    real = tracking.LinearisedFunctional

    def failing_after_phi(rf, c):
        if not np.array_equal(c, start):
            raise lr.ConvergenceError("Newton did not converge (injected)")
        return real(rf, c)

    def failing_finish(c, tol):
        raise lr.ConvergenceError("Newton did not converge (injected)")

    monkeypatch.setattr(tracking, "MAX_TRIALS", 0)  # straight to L-BFGS-B on Phi
    if where == "linearisation":
        monkeypatch.setattr(tracking, "LinearisedFunctional", failing_after_phi)
    else:  # minimize's own last evaluation of its answer
        monkeypatch.setattr(tracker, "_finish_on_phi", failing_finish)
    step = tracker.update(clouds[3])
    assert not step.failed and not step.converged, step.reason
    assert "could not be solved again" in step.reason, step.reason
    assert np.array_equal(step.control, start) and np.array_equal(tracker.current, start)
    assert np.allclose(step.force, control.resultant(start)) and not step.restart
    model.start_from(np.zeros_like(model.u.x.array), None)
    model.solve(control.load(start))  # the state reported is the start's equilibrium
    ref = model.body.to_input_order(model.u.x.array.reshape(-1, 3))
    assert np.allclose(step.displacement, ref, atol=1e-9 * np.abs(ref).max())
    monkeypatch.undo()
    nxt = tracker.update(clouds[4])
    err = np.linalg.norm(nxt.force - truths[4]) / np.linalg.norm(truths[4])
    assert nxt.converged and err < 0.03, (nxt.reason, err)


def test_an_unstable_trial_state_is_never_taken(box_mesh, monkeypatch):
    """A trial point whose equilibrium the factorisation finds unstable is rejected:
    the step goes on from a smaller trust region and reports another state."""
    model, control, truths, clouds = _sequence(box_mesh, "neohookean")
    tracker = lr.Tracker(model, control, gtol=1e-6)
    tracker._carry = False  # a linearisation (and a stability verdict) at every trial
    for cloud in clouds[:2]:
        tracker.update(cloud)
    refused, stable = [], model.tangent_stable

    def judged():
        if not refused:  # the first state factorised in this frame: "unstable"
            refused.append(model.u.x.array.copy())
            return False
        return stable()

    monkeypatch.setattr(model, "tangent_stable", judged)
    step = tracker.update(clouds[2])
    assert refused, "no trial state was factorised"
    u = model.body.to_input_order(refused[0].reshape(-1, 3))
    assert not np.allclose(step.displacement, u, rtol=0, atol=1e-9 * np.abs(u).max())
    err = np.linalg.norm(step.force - truths[2]) / np.linalg.norm(truths[2])
    assert step.converged and err < 0.03, (step.reason, err)
    assert tracker._radius < np.inf  # the rejection shrank the trust region


def test_bad_input_changes_nothing(box_mesh, tmp_path):
    model, control, truths, clouds = _sequence(box_mesh)
    tracker = lr.Tracker(model, control)
    tracker.update(clouds[0])
    with pytest.raises(ValueError, match="non-finite"):
        tracker.update(np.full((10, 3), np.nan))
    # a file refused is named (millimetres read as metres)
    np.savetxt(tmp_path / "frame-mm.txt", 1e3 * clouds[1])
    with pytest.raises(lr.CloudError, match="frame-mm.txt is .* times the size"):
        tracker.update(tmp_path / "frame-mm.txt")
    assert len(tracker.steps) == 1
    with pytest.raises(ValueError, match="rule"):
        lr.Tracker(model, control, rule="paper")
    # a loss is checked when the tracker is made, not at its first cloud
    for kw, match in (({"loss": "huber"}, "delta"), ({"loss": "bogus"}, "loss"),
                      ({"loss": "trimmed", "trim": 2.0}, "trim")):
        with pytest.raises(ValueError, match=match):
            lr.Tracker(model, control, **kw)
    # track(): a cloud it cannot read ends it, with the steps before it
    with pytest.raises(lr.TrackingError, match="missing.txt .step 2.") as e:
        lr.track(model, control, clouds[:2] + ["missing.txt"] + clouds[2:], progress=False)
    assert e.value.index == 2 and [s.step for s in e.value.steps] == [0, 1]
    assert isinstance(e.value.__cause__, lr.CloudError)


@pytest.mark.data
@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="the benchmark is a serial run")
def test_benchmark_runs_on_three_steps(data_dir, tmp_path):
    out = tmp_path / "seq.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "force_sequences.py"),
                    "--data", str(data_dir), "--model", "linear", "--sequences", "s1",
                    "--steps", "3", "--json", str(out)], check=True, capture_output=True)
    (row,) = json.loads(out.read_text())["sequences"]
    assert row["steps"] == 3 and row["converged_steps"] == 3
    assert {"model", "sequence", "ms_per_update", "evaluations_per_update", "error_percent",
            "converged_steps", "setup_s"} <= set(row)
    assert row["error_percent"] < 20


@pytest.mark.data
@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="the benchmark is a serial run")
def test_benchmark_makes_and_runs_held_out_sequences(data_dir, tmp_path):
    # sequences made like the published ones on mesh-default, run on mesh-remeshed
    out, seqs = tmp_path / "held.json", tmp_path / "held"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "force_sequences.py"),
                    "--data", str(data_dir), "--model", "linear", "--held-out", "1",
                    "--steps", "3", "--held-out-dir", str(seqs), "--json", str(out)],
                   check=True, capture_output=True)
    result = json.loads(out.read_text())
    (row,) = result["sequences"]
    assert result["held_out"] == 1 and row["sequence"].startswith("h")
    assert row["steps"] == 3 and row["converged_steps"] == 3, row["reasons"]
    folder = seqs / "linear" / row["sequence"]
    assert len(list((folder / "pointclouds").glob("pc*.txt"))) == 50
    assert np.load(folder / "true-forces.npy").shape == (50, 3)
    assert row["error_percent"] < 20


def test_a_shared_reduced_operator_gives_the_same_functional(box_mesh):
    model, control, truths, clouds = _sequence(box_mesh)
    first = lr.ReducedFunctional(model, control, lr.Misfit(model.body, clouds[0]))
    shared = lr.ReducedFunctional(model, control, lr.Misfit(model.body, clouds[3]), share=first)
    own = lr.ReducedFunctional(model, control, lr.Misfit(model.body, clouds[3]))
    c = control.uniform((1.0, -2.0, 150.0))
    (v1, g1), (v2, g2) = shared.evaluate(c), own.evaluate(c)
    assert v1 == pytest.approx(v2, rel=1e-12) and np.allclose(g1, g2, rtol=1e-10, atol=0)
    assert np.allclose(shared.displacement(c).x.array, own.displacement(c).x.array)
    # two functionals writing the one model's state in turn: each gets its own back
    u_c = own.displacement(c).x.array.copy()
    shared.displacement(2 * c)
    assert np.allclose(own.displacement(c).x.array, u_c)
    with pytest.raises(ValueError, match="share"):
        lr.ReducedFunctional(model, lr.Control(model.body, "nodal"),
                             lr.Misfit(model.body, clouds[3]), share=first)


def test_a_restored_tracker_goes_on_as_the_first_would(box_mesh):
    """state() after some frames, restore() in a new tracker on the same model: the
    next frames come out as in the uninterrupted run."""
    model, control, _, clouds = _sequence(box_mesh)
    first = lr.Tracker(model, control)
    with pytest.raises(RuntimeError, match="no cloud"):
        first.state()
    head = first.run(clouds[:4], progress=False)
    saved = json.loads(json.dumps(first.state()))  # as a checkpoint file holds it
    tail = first.run(clouds[4:], progress=False)
    again = lr.Tracker(model, control)
    again.restore(saved, clouds[0])
    assert again.tolerance == first.tolerance and np.array_equal(again.current, head[-1].control)
    for a, b in zip(again.run(clouds[4:], progress=False), tail, strict=True):
        assert np.allclose(a.force, b.force, rtol=1e-9, atol=0), (a.force, b.force)
        assert a.evaluations == b.evaluations
    for bad, message in [({"tolerance": 1.0}, "lacks"),
                         ({**saved, "current": saved["current"][:-1]}, "finite values"),
                         ({**saved, "first_rms": -1.0}, "first_rms"),
                         ({**saved, "steps": -1}, "steps"),
                         ({**saved, "objective_scale": -1.0}, "objective_scale"),
                         ({**saved, "tolerance": float("nan")}, "tolerance")]:
        with pytest.raises(ValueError, match=message):
            lr.Tracker(model, control).restore(bad, clouds[0])
    # another tracker's state: its threshold and control mean something else here (a
    # nodal threshold read as an l2 one stopped a frame after 2 iterations, 17 % off)
    nodal = lr.Control(model.body, "nodal")
    with pytest.raises(ValueError, match="inner_product 'l2' there, 'nodal' here"):
        lr.Tracker(model, nodal).restore(saved, clouds[0])
    with pytest.raises(ValueError, match="gtol 0.0005 there, 1e-05 here"):
        lr.Tracker(model, control, gtol=1e-5).restore(saved, clouds[0])
    with pytest.raises(ValueError, match="rule 'sequence' there, 'relative' here"):
        lr.Tracker(model, control, rule="relative").restore(saved, clouds[0])
    old = {k: v for k, v in saved.items() if k != "setup"}  # an earlier release's state
    lr.Tracker(model, control).restore(old, clouds[0])
    # an h1 control's threshold is in its variable: another length is another tracker
    h1 = lr.Tracker(model, SobolevControl(model.body, 0.01))
    h1.run(clouds[:2], progress=False)
    state = json.loads(json.dumps(h1.state()))
    lr.Tracker(model, SobolevControl(model.body, 0.01)).restore(state, clouds[0])
    with pytest.raises(ValueError, match="length 0.01 there, 0.02 here"):
        lr.Tracker(model, SobolevControl(model.body, 0.02)).restore(state, clouds[0])


def test_tracker_arguments_are_checked_when_it_is_built(box_mesh):
    model, control, _, _ = _sequence(box_mesh)
    for kw, message in [({"moment_point": (1.0, 2.0)}, "moment_point"),
                        ({"memory": 0}, "memory"), ({"factr": -1.0}, "factr")]:
        with pytest.raises(ValueError, match=message):
            lr.Tracker(model, control, **kw)
        with pytest.raises(ValueError, match=message):  # not blamed on a cloud
            lr.track(model, control, [], **kw)


def test_a_restored_nonlinear_tracker_solves_as_accurately_and_numbers_on(box_mesh):
    """A hyperelastic tracker's Newton tolerance comes from the first frame's fit: a
    tracker restored on a fresh model takes it from the state, not from the frame it
    resumes with, and numbers its steps after the restored ones."""
    model, control, _, clouds = _sequence(box_mesh, "neohookean")
    first = lr.Tracker(model, control)
    first.run(clouds[:3], progress=False)
    saved = json.loads(json.dumps(first.state()))
    assert saved["steps"] == 3 and saved["first_rms"] == first.steps[0].rms
    fresh = lr.ForwardModel(model.body, model.material)
    default = fresh.load_rtol
    again = lr.Tracker(fresh, control)
    again.restore(saved, clouds[0])
    wanted = first.model_settings["load_rtol"]
    assert again.model_settings["load_rtol"] == pytest.approx(wanted, rel=1e-9)
    assert not wanted == pytest.approx(default, rel=1e-3) and fresh.load_rtol == default
    step = again.update(clouds[3])
    assert step.step == 3 and step.converged, step.reason
    # the resumed frame's own fit changes nothing
    assert again.model_settings["load_rtol"] == pytest.approx(wanted, rel=1e-9)
    assert again.state()["steps"] == 4 and again.state()["first_rms"] == saved["first_rms"]


def test_a_sequence_precomputes_the_response_whatever_the_controls_size(box_mesh,
                                                                        monkeypatch):
    """One registration's "auto" stops at DENSE_LIMIT control values; a sequence of
    clouds amortises the precomputation, so the tracker's takes it within the memory
    budget (a 726-value control on a 3 mm phantom: updates 6.5-7.2 s without, 1.0 s with)."""
    from liverreg import reduced

    model, control, _, clouds = _sequence(box_mesh)
    monkeypatch.setattr(reduced, "DENSE_LIMIT", control.size - 1)
    single = lr.ReducedFunctional(model, control, lr.Misfit(model.body, clouds[0]))
    assert not single.dense
    tracker = lr.Tracker(model, control)
    tracker.update(clouds[0])
    assert tracker.rf.dense
    monkeypatch.setattr(reduced, "DENSE_BYTES", 0)  # beyond the budget: solves
    again = lr.Tracker(model, control)
    again.update(clouds[0])
    assert not again.rf.dense


def _letting_go(box_mesh, material, ratio):
    """Two frames of one pull, the second ``ratio`` times the first (a tool letting go,
    or pulling harder): the model, control, true resultants and clouds."""
    body = make_body(box_mesh(*BOX, 0.0125), matching=lr.Box((-1, -1, BOX[2] - 1e-9),
                                                             (1, 1, BOX[2] + 1e-9)))
    model = lr.ForwardModel(body, MATERIALS[material])
    control = lr.Control(body, "l2")
    truths, clouds = [], []
    for k, s in enumerate((1.0, ratio)):
        c = true_traction(control, (50.0 * s, 30.0 * s, 200.0 * s))
        clouds.append(observed_cloud(body, model, control, c, n_per_triangle=2, seed=k))
        truths.append(control.resultant(c))
    model.solve(None)
    return model, control, truths, clouds


@pytest.mark.parametrize("material", ["linear", "neohookean"])
def test_a_warm_start_is_scaled_to_fit_its_cloud(box_mesh, material):
    """A pull let go to 60 %: the frame starts from the last estimate scaled by the
    factor that fits its cloud, about 0.6 (the closest points' changes and, for a
    hyperelastic body, the linearisation aside), and so keeps the last estimate's
    accuracy, where from the last estimate as it is the frame stops with what the
    misfit sees least of the last pull."""
    model, control, truths, clouds = _letting_go(box_mesh, material, 0.6)
    tracker = lr.Tracker(model, control, scale_start=True)
    steps = tracker.run(clouds, progress=False)
    assert steps[0].start_scale is None
    assert steps[1].start_scale == pytest.approx(0.6, abs=0.05), steps[1].start_scale
    assert steps[1].summary()["start_scale"] == steps[1].start_scale
    err = [np.linalg.norm(s.force - f) / np.linalg.norm(f)
           for s, f in zip(steps, truths, strict=True)]
    assert all(s.converged for s in steps)
    # the first frame's error, scaled (the paper's rule stops early on these clouds)
    assert err[1] < err[0] + 0.02, err
    plain = lr.Tracker(lr.ForwardModel(model.body, MATERIALS[material]), control,
                       scale_start=False)
    unscaled = plain.run(clouds, progress=False)
    assert unscaled[1].start_scale is None
    assert unscaled[1].iterations > steps[1].iterations, (unscaled[1].reason, steps[1].reason)


def test_the_start_is_scaled_only_when_asked(box_mesh):
    model, control, truths, clouds = _letting_go(box_mesh, "linear", 0.6)
    assert lr.Tracker(model, control).run(clouds, progress=False)[1].start_scale is None
    nonlinear = lr.ForwardModel(model.body, MATERIALS["neohookean"])
    assert not lr.Tracker(nonlinear, control).scale_start
    with pytest.raises(ValueError, match="scale_start"):
        lr.Tracker(model, control, scale_start="yes")


def test_the_scale_minimises_phi_along_the_warm_start_within_the_bounds(box_mesh):
    """For a linear model the factor is the minimiser of Phi along the last control, to
    the closest points' changes; a bound it would cross caps it there."""
    model, control, truths, clouds = _letting_go(box_mesh, "linear", 1.6)
    tracker = lr.Tracker(model, control, scale_start=True)
    tracker.update(clouds[0])
    c = tracker.current.copy()
    tracker.rf.set_points(clouds[1])
    a = tracker._scale(1, c, tracker.rf)
    assert a == pytest.approx(1.6, rel=0.05)

    def phi(s):
        return tracker.rf(control.to_optimizer(s * a * c))[0]

    values = [phi(s) for s in (0.9, 1.0, 1.1)]
    assert values[1] < values[0] and values[1] < values[2], values
    hi = 1.2 * np.max(c)
    capped = lr.Tracker(model, control, bounds=(None, hi), scale_start=True)
    capped.update(clouds[0])
    capped.rf.set_points(clouds[1])
    c = capped.current.copy()
    b = capped._scale(1, c, capped.rf)
    assert b == pytest.approx(hi / np.max(c), rel=1e-12) and b < a


@pytest.mark.parametrize("how", ["failed", "unstable"])
def test_a_scaled_start_that_cannot_be_taken_leaves_the_frame_at_the_last_control(
        box_mesh, monkeypatch, how):
    """The scaled start of a hyperelastic frame is solved and linearised as a trial
    point: when its solve fails or its state is unstable it is not taken, and the
    frame goes on from the last control, to the answer without scaling (to the solves'
    accuracy)."""
    model, control, truths, clouds = _letting_go(box_mesh, "neohookean", 0.6)
    tracker = lr.Tracker(model, control, gtol=1e-6, scale_start=True)
    tracker.update(clouds[0])
    start, evaluate, stable = tracker.current.copy(), tracker.rf.evaluate, model.tangent_stable
    refused = []

    def failing(c):  # the scaled start: the first solve away from the last control
        if not refused and not np.array_equal(c, start):
            refused.append(c.copy())
            raise lr.ConvergenceError("Newton did not converge (injected)")
        return evaluate(c)

    def judged():
        if not refused:
            refused.append(model.u.x.array.copy())
            return False
        return stable()

    if how == "failed":
        monkeypatch.setattr(tracker.rf, "evaluate", failing)
    else:
        monkeypatch.setattr(model, "tangent_stable", judged)
    step = tracker.update(clouds[1])
    assert refused and step.start_scale is None and step.converged, step.reason
    if how == "failed":  # the solve refused was the scaled start's
        assert np.allclose(refused[0] / start, refused[0][0] / start[0])
    plain = lr.Tracker(lr.ForwardModel(model.body, model.material), control, gtol=1e-6)
    same = plain.run(clouds, progress=False)[1]
    print("refused", how, step.force, same.force)
    assert np.allclose(step.force, same.force, rtol=1e-3), (step.force, same.force)
    monkeypatch.undo()  # the same frames untouched: that frame's start is scaled
    again = lr.Tracker(lr.ForwardModel(model.body, model.material), control, gtol=1e-6,
                       scale_start=True)
    assert again.run(clouds, progress=False)[1].start_scale is not None
