"""Force tracking over a sequence of point clouds: one registration per frame, warm-started.

A tool pulls on the organ, a camera delivers a cloud per frame, and the force is
estimated frame after frame. `Tracker` is built once per sequence and keeps what does
not change between frames: the model and its factorisation (for a linear model with a
small control, the reduced operator), the control, the misfit's surface structures and
the last state. `Tracker.update` swaps the points in and registers from the previous
frame's control.

Stopping rule (``rule="sequence"``, the paper's, the default): the inf-norm of the
projected gradient below ``gtol`` times its value at zero control for the FIRST cloud,
a threshold held fixed for the whole sequence. A rule relative to each run's start
(``"relative"``) would ask a warm start, whose gradient is already small, for ever
smaller gradients and run it to the iteration limit. Stopping early is also what keeps
this ill-posed problem from fitting each frame's noise. The first cloud's gradient at
zero stands for the problem's scale only if that cloud shows the deformation: one of
the organ at rest (the camera on before the tool touches) has a gradient of noise and
round-off, and a threshold thousands of times too small (4.6e-11 against 3.2e-7 on a
12 mm pull of the phantom, `benchmarks/README.md`). So a later cloud
whose start (the last control) has a projected gradient more than `RESTART_RATIO` (10)
times that reference becomes the reference (`Tracker.reference`) and is registered
from zero, as a first cloud is, with a warning in its step: the first cloud showed an
order of magnitude less than the sequence does. A warm start near its cloud does not
get there, nor does a pull that starts weak and grows frame by frame; below that
ratio the paper's rule is kept as it is (a first frame that ended unconverged gives
its next frame a start 3.7 times the reference on the held-out h16: raising the
threshold there made the errors worse). Only a reference that showed no deformation
is replaced so: one whose misfit at zero control is at most `SEEN_RATIO` (2) squared
times its fit's (RMS distances over the points the loss fits within a factor of 2), as
noise is. After one that did, a far larger pull is a harder frame, tracked with the same
threshold (re-based on it, every later frame stopped earlier: on a review's beam
sequence, 27-49 % errors against 1-4 %).

First step (``first_step="gauss-newton"``, the default): L-BFGS-B's first step has
unit length in its variable whatever the problem's scale (a 1 N trial for a 0.5 N
force, which a hyperelastic model pays for with hundreds of Newton iterations). The
tracker sets it to the minimiser, along the steepest descent direction, of the
Gauss-Newton point-to-plane model of the misfit (exact for a linear model).

Scaled start (``scale_start=True``; off by default): a frame starts from the last
control c scaled by the factor a >= 0 that best fits its cloud, the Gauss-Newton
(point-to-plane) minimiser of Phi along c (capped by the bounds); a = 0 is rest, a = 1
the last estimate. A warm start is a prior of the last estimate's shape, and early
stopping keeps what of it the frame's cloud does not contradict: when a pull grows or
lets go, the unscaled start keeps the components the closest-point misfit sees least
at the old magnitude (on the published neo-Hookean s5, a tool letting go, the last 15
frames 38-114 % off, 17-30 % with the scaled start). With linearised steps a c is a
trial point as the trust region's are (a Newton and an adjoint solve, and a
factorisation unless S is carried to it; taken when Phi fell by `ACCEPT_RATIO` of the
linearisation's prediction and its state is stable, else the frame starts from c); for
L-BFGS-B on Phi, one evaluation. Under the sequence rule it is skipped when Phi's slope
along c is one a projected gradient within the threshold could give (|g . z| <= tol
|z|_1). Measured (benchmarks/README.md): with the neo-Hookean model it lowered the error
on 4 of the 5 published sequences (s5 29.4 -> 16.1 %) and on 11 held-out ones by 0.4
point on average (from 1.3 points lower to 0.6 higher), but took up to 78 % more Newton
iterations per frame (15 % fewer on s5) and brought no sequence under the 10 % it was
over; with the linear model, no gain on 20 sequences. Hence off by default.

Linearised steps (``linearised``; by default for a nonlinear material with at most
`DENSE_LIMIT` control values). An evaluation of Phi for a hyperelastic model is a
Newton and an adjoint solve (0.3 s on the liver), and L-BFGS-B asks for 5 to 45 per
frame. A frame is minimised instead on linearisations Phi_lin(c') = J(s(c) + S (c' - c))
+ R(c') (`liverreg.surrogate`; S the exact derivative of the matching surface at c,
from one factorisation and one multi-right-hand-side solve), as a trust-region method:

- L-BFGS-B runs on Phi_lin from c with the frame's rule, memory and first step, for at
  most n iterations (n the control's size: a full-memory quasi-Newton method minimises
  a quadratic in about n; beyond them the closest points' kinks set its pace), and never
  past a prediction below zero, which Phi cannot take (a rebased linearisation's linear
  term is unbounded below). Its answer is a trial point, where one Newton solve, from
  c's own state, gives Phi.
- The trial is taken when Phi fell by at least `ACCEPT_RATIO` of the predicted
  decrease and its state is a stable equilibrium (no negative pivot in the
  factorisation the next linearisation needs anyway: an unstable state is not one a
  body shows). Otherwise the next trial stays within a quarter of the step: a box about
  c, which L-BFGS-B takes as bounds (for the h1 control a box in its variable z = L^T c,
  since a box in c is none in z). The radius doubles after a good prediction that
  reached it, is set to half the step when Newton needed load steps to reach the
  trial, and is carried from frame to frame.
- A factorisation costs a few Newton iterations, so S is carried to a taken trial while
  Phi's gradient there differs from the linearisation's by less than the threshold
  (`LinearisedFunctional.rebased`), and is computed anew otherwise; a state reached
  with a carried S that proves unstable sends the frame back to the last state known
  to be stable.
- The frame ends when Phi's own projected gradient meets the rule: the test L-BFGS-B on
  Phi would apply, so early stopping's regularisation is kept (for a linear model
  Phi_lin is Phi). After `MAX_TRIALS` trial points, or when the linearisation offers no
  decrease round-off resolves, L-BFGS-B on Phi finishes the frame; if its answer cannot
  be solved again (near a limit point), the frame ends, not converged, at its start.

Smoothed restart (``smooth_restart``, linearised mode with a traction control): frames
out of trial points sit, on the published neo-Hookean sequences, near a local
stability limit: the estimate's traction pinches a few cells, a local mode of the
tangent softens frame after frame, and Newton from the frame's equilibrium fails for
load changes of a fraction of a pascal. Once per frame such a frame goes on, with a new
trial budget, from its traction smoothed at the mesh's scale, s with (M + h^2 K) s =
M c (M the boundary mass, K the surface stiffness, h
`liverreg.control.loaded_edge_length`): the resultant is kept exactly (unless a bound
clips s), the node-to-node pinching is damped by about 1 / (1 + pi^2). Its state is
solved from rest; if that fails or is unstable, L-BFGS-B on Phi finishes the frame.

Trial points beyond a limit point (``trial_load_steps=1``, the default, a nonlinear
model): when Newton fails from an equilibrium under load, the load is, more often than
not, beyond a limit point of the path from it, or beyond where the linearisation holds,
and load steps cannot pass a limit point. Such a trial is rejected at once (the model's
``warm_load_steps`` during the update) and the trust region, or L-BFGS-B's line
search, shortens the step; a solve from rest keeps its load steps.
``trial_load_steps=None`` gives the model's own.

The control of a hyperelastic model: prefer ``Control(body, "l2")``. With ``"nodal"``
the steps are forces on single nodes, and a point force on a hyperelastic body has no
finite-energy equilibrium: near one the discrete body has limit points, where every
trial solve fails.

Accuracy of the solves (``solve_accuracy``, a nonlinear model under the sequence
rule): the errors the solves put in the gradient and in Phi need only be far below
what the rule and the line search resolve. An adjoint residual r changes the gradient
by about |r| / |rhs| of its scale, so the adjoint is solved to a relative residual
``solve_accuracy * gtol`` (5e-6 with the defaults, against the model's own 1e-10).
A relative state error e moves the surface by about e U (U the displacement, about
rms0, the cloud's RMS distance at zero control) and changes J = rms^2 / 2 by about
rms e U, a relative 2 e rms0 / rms (rms: the first frame's fit), so Newton stops, from
the second frame on, at ``solve_accuracy * gtol * rms / (2 rms0)`` of the load.
Loosening Newton as far as the adjoint made the line search fail near the stopping
point. The tests check the gradient against exact solves.

Each choice above was measured; the figures are in benchmarks/README.md ("Neo-Hookean"
sections of force_sequences.py, and "Why the tracker is built as it is").
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg
from numpy.typing import ArrayLike

from ._mpi import on_root
from .checks import bound_warnings, deformation_warnings, outlier_warnings
from .control import Control, Regularisation, as_point, loaded_edge_length
from .forward import ConvergenceError, ForwardModel, LinearSolveError
from .misfit import Misfit, check_loss, load_points
from .optimize import MAX_FAILED_TRIALS, Iteration, _projected, control_bounds, minimize
from .pointcloud import Cloud
from .reduced import DENSE_LIMIT, ReducedFunctional, dense_fits
from .surrogate import LinearisedFunctional

log = logging.getLogger("liverreg")

RULES = ("sequence", "relative")
#: a frame whose start's projected gradient is more than this times the sequence rule's
#: reference becomes the reference and starts from zero (see the module): the first
#: cloud showed an order of magnitude less than the sequence does (a cloud at rest)
RESTART_RATIO = 10.0
#: a reference cloud showed a deformation when its misfit at zero control is more than
#: this squared times its fit's (its RMS distance over the points the loss fits, this
#: many times): a fit of noise alone by p of m values keeps sqrt(1 - p/m) of its RMS,
#: over half unless p > 3m/4
SEEN_RATIO = 2.0
#: default ``solve_accuracy``: the gradient error of the solves, relative to the
#: stopping threshold (see the module)
SOLVE_ACCURACY = 1e-2
FIRST_STEPS = ("gauss-newton", "unit")
#: trial points of a frame at most (``linearised`` mode): typical frames need 1-3;
#: a frame that needs more is finished by L-BFGS-B on Phi itself
MAX_TRIALS = 10
#: a trial point is accepted when Phi fell by at least this fraction of the decrease
#: its linearisation predicted (a trust-region test, see the module)
ACCEPT_RATIO = 0.1


def _impossible_prediction(it: Iteration) -> str | None:
    """`minimize`'s callback on a linearisation: stop where it predicts Phi < 0 (a
    rebased one's linear term is unbounded below), beyond where it holds."""
    if it.objective < 0:
        return "the linearisation predicts a negative Phi"
    return None


@dataclass
class TrackingStep:
    """What one frame of a sequence gave.

    Attributes:
        step: index of the frame (0 for the first cloud).
        force, moment: resultant force (N) and moment (N m, about ``moment_point``).
        nodal_forces, displacement: (n_input, 3) in the node order of the input file.
        control: the control vector (see `Control`).
        evaluations, iterations: of Phi, and of L-BFGS-B, in this frame.
        newton_iterations: Newton iterations of the forward solves (0 if linear).
        time: wall-clock seconds of the update (point swap included).
        misfit: J at the control; rms: RMS distance of the points (metres).
        reason: why L-BFGS-B stopped (or what failed).
        converged: True when stopped by the stopping rule or L-BFGS-B's own tests.
        failed: True when a solve failed: force, displacement and control are then
            NaN and the tracker goes on from the last good control.
        error: the failure's message, if any.
        history: the L-BFGS-B iterations of this frame (linearised mode: its accepted
            trust-region steps, a linearisation each).
        warnings: what a careful user should read (cloud, bounds, plausibility; the
            forward solves that failed in a line search on Phi, and those at the trial
            points of a frame that did not converge).
        forward_reason: why the last nonlinear solve of the step stopped ("" if linear).
        linearisations, linearised_evaluations: in ``linearised`` mode, the
            linearisations built in this frame (factorisations) and the evaluations
            of linearised functionals (cheap ones); ``evaluations`` counts those of
            Phi (a nonlinear solve and an adjoint each) either way.
        restart: True when this frame ran out of trial points and went on from its
            control smoothed (``smooth_restart``, see `liverreg.tracking`).
        start_scale: the factor the last control was scaled by to start this frame
            (``scale_start``, see `liverreg.tracking`); None when it was not.
    """

    step: int
    force: np.ndarray
    moment: np.ndarray
    nodal_forces: np.ndarray
    displacement: np.ndarray
    control: np.ndarray
    evaluations: int
    iterations: int
    newton_iterations: int
    time: float
    misfit: float
    rms: float
    reason: str
    converged: bool
    failed: bool = False
    error: str | None = None
    history: list[Iteration] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    forward_reason: str = ""
    linearisations: int = 0
    linearised_evaluations: int = 0
    restart: bool = False
    start_scale: float | None = None

    def summary(self) -> dict:
        """The scalars of the step, JSON-friendly."""
        return {"step": self.step, "force": self.force.tolist(), "moment": self.moment.tolist(),
                "norm": float(np.linalg.norm(self.force)), "evaluations": self.evaluations,
                "iterations": self.iterations, "newton_iterations": self.newton_iterations,
                "time_s": self.time, "misfit": self.misfit, "rms": self.rms,
                "reason": self.reason, "converged": self.converged, "failed": self.failed,
                "error": self.error, "warnings": list(self.warnings),
                "forward_reason": self.forward_reason,
                "linearisations": self.linearisations,
                "linearised_evaluations": self.linearised_evaluations,
                "restart": self.restart, "start_scale": self.start_scale}


class Tracker:
    """Registration of a sequence of clouds, each warm-started from the last good one.

    A model serves one tracker at a time: a nonlinear model remembers equilibria and
    keeps a lagged factorisation, so two trackers updating one model in turn start
    their solves from each other's states, and their paths (and early-stopped answers)
    depend on each other. Build a `ForwardModel` per tracker.

    Args:
        model: the direct model (built once: its factorisation is reused).
        control: the control on the loaded zone.
        bounds, zone_weights: the admissible set (see `liverreg.control_bounds`).
        rule: ``"sequence"`` (threshold from the first cloud, held fixed) or
            ``"relative"`` (relative to each run's first gradient, `minimize`'s rule).
        gtol: the factor of either rule (5e-4, the paper's).
        maxiter: L-BFGS-B iterations per frame at most.
        memory: L-BFGS-B corrections kept; default the control's size (the paper's).
        factr: L-BFGS-B's relative decrease test in units of machine epsilon (10,
            the paper's).
        first_step: ``"gauss-newton"`` or ``"unit"`` (L-BFGS-B's own), see the module.
        regularisation: optional `Regularisation`.
        reduced_operator: passed to `ReducedFunctional`; ``"auto"`` (default): the
            precomputed response for a linear model whenever it fits
            `liverreg.reduced.DENSE_BYTES`, whatever the control's size (a sequence
            of clouds pays for it many times over).
        loss, delta, trim: the misfit's loss (see `Misfit`).
        moment_point: point the moments are taken about (default: the origin).
        plausibility: check each step's displacement and strain (`liverreg.checks`,
            into ``TrackingStep.warnings``): off by default, since on a liver mesh it
            costs more than a linear update itself; the command line turns it on.
        solve_accuracy: for a nonlinear model under the sequence rule, the model's
            ``adjoint_rtol`` (at the first cloud) and ``load_rtol`` (after the first
            frame) are loosened, never tightened, to what the stopping rule and the
            line search need (see the module); None leaves them alone.
        linearised: minimise each frame on linearisations of Phi at solved states,
            one nonlinear solve per linearisation (see the module); ``"auto"``: for
            a nonlinear material with a control of at most `DENSE_LIMIT` values (a
            linear model's reduced operator is already exact).
        trial_load_steps: the model's ``warm_load_steps`` during an update: how
            many load steps a solve from an equilibrium under load may take (1: none,
            the trial is rejected at Newton's first failure; see the module).
            Default 1; None: the model's own setting (load steps as for any solve).
        smooth_restart: in ``linearised`` mode with a traction control (``l2``,
            ``h1``), a frame out of trial points goes on, once, from its control
            smoothed at the mesh's scale, the resultant kept, solved from rest (see
            the module); False: it is finished by L-BFGS-B on Phi at once.
        scale_start: start each frame from the last control scaled to fit its cloud
            (see the module): lower errors for a hyperelastic model whose pull grows or
            lets go, at about one Newton solve more per frame; off by default.
    """

    def __init__(self, model: ForwardModel, control: Control, *, bounds=None,
                 zone_weights=None, rule: str = "sequence", gtol: float = 5e-4,
                 maxiter: int = 1000, memory: int | None = None, factr: float = 10.0,
                 first_step: str = "gauss-newton", regularisation: Regularisation | None = None,
                 reduced_operator="auto", loss: str = "l2", delta: float | None = None,
                 trim: float = 0.1, moment_point=(0.0, 0.0, 0.0), plausibility: bool = False,
                 solve_accuracy: float | None = SOLVE_ACCURACY, linearised="auto",
                 trial_load_steps: int | None = 1, smooth_restart: bool = True,
                 scale_start: bool = False):
        if model.body is not control.body:
            raise ValueError("model and control must be built on the same body")
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        if first_step not in FIRST_STEPS:
            raise ValueError(f"first_step must be one of {FIRST_STEPS}, got {first_step!r}")
        if not gtol > 0:
            raise ValueError(f"gtol must be > 0, got {gtol}")
        if int(maxiter) < 1:
            raise ValueError(f"maxiter must be >= 1, got {maxiter}")
        if memory is not None and int(memory) < 1:
            raise ValueError(f"memory must be >= 1 (or None: the control's size), got {memory}")
        if not (np.isfinite(factr) and factr > 0):
            raise ValueError(f"factr must be finite and > 0, got {factr}")
        if solve_accuracy is not None and not 0 < solve_accuracy < 1:
            raise ValueError(f"solve_accuracy must be in (0, 1) or None, got {solve_accuracy}")
        if trial_load_steps is not None and int(trial_load_steps) < 1:
            raise ValueError(f"trial_load_steps must be >= 1 or None, got {trial_load_steps}")
        self.trial_load_steps = None if trial_load_steps is None else int(trial_load_steps)
        if linearised not in ("auto", True, False):
            raise ValueError(f"linearised must be 'auto', True or False, got {linearised!r}")
        self.solve_accuracy = solve_accuracy
        self.linearised = (not model.material.is_linear and control.size <= DENSE_LIMIT
                           if linearised == "auto" else bool(linearised))
        if scale_start not in (True, False):
            raise ValueError(f"scale_start must be True or False, got {scale_start!r}")
        self.scale_start = bool(scale_start)
        self._lin: LinearisedFunctional | None = None  # at the last good control
        # the trust radius of linearised steps (in c, or in z for the h1 control)
        self._radius = np.inf
        self._verified: LinearisedFunctional | None = None  # the last one built
        # the equilibrium of the last good control (linearised steps): a frame that has
        # to solve there again starts from it, not from the model's nearest state by load
        self._current_state: np.ndarray | None = None
        self._carry = True  # whether S may be carried to a trial point (see the module)
        self.smooth_restart = bool(smooth_restart)
        self.model, self.control = model, control
        self.rule, self.gtol, self.maxiter = rule, gtol, int(maxiter)
        self.memory = control.size if memory is None else int(memory)
        self.factr, self.first_step = factr, first_step
        self.regularisation, self.reduced_operator = regularisation, reduced_operator
        check_loss(loss, delta, trim)  # (now, not at the first cloud)
        self.misfit_options = {"loss": loss, "delta": delta, "trim": trim}
        self.moment_point = as_point(moment_point, "moment_point must be 3 finite coordinates")
        self.plausibility = bool(plausibility)
        self.bounds = control_bounds(control, bounds, zone_weights)
        self.rf: ReducedFunctional | None = None
        #: the absolute threshold of the sequence rule (set by the first cloud)
        self.tolerance: float | None = None
        #: the projected gradient (inf-norm, L-BFGS-B's variable) the threshold is gtol
        #: times: the first cloud's at zero control, raised by a later cloud's start
        self.reference: float | None = None
        #: the next frame's start: the last frame's control (of the last one that did
        #: not fail), unless the organ at rest fits the next cloud better
        self.current = np.zeros(control.size)
        #: the steps of this object's updates (a `restore` does not bring back earlier
        #: ones: `frames` counts them)
        self.steps: list[TrackingStep] = []
        self.frames = 0  # frames registered in this sequence (restored ones included)
        self._first_rms: float | None = None  # the first good frame's RMS distance
        # J of the reference cloud at zero control, and of the first good frame's fit: what
        # the loss fits (a robust loss's outliers, zero weights left out), unlike the RMS
        self._misfit0: float | None = None
        self._first_misfit: float | None = None
        self.setup_time = 0.0
        self.objective_scale = 1.0
        self.rms0 = 0.0  # RMS distance of the first cloud at zero control
        #: the model's tolerances the tracker solves with (`_set_solve_accuracy`), set
        #: on the model during its updates only
        self.model_settings: dict = {}

    # -- one frame ------------------------------------------------------------------
    def update(self, cloud: Cloud, weights: ArrayLike | None = None) -> TrackingStep:
        """Register the next cloud, warm-started from the last control (of the last
        frame that did not fail; from zero when the organ at rest fits the cloud better).

        Args:
            cloud: (m, 3) points (metres) or a file of them.
            weights: optional per-point weights.

        Returns:
            The `TrackingStep`, also appended to ``steps``.

        Raises:
            ValueError: on an unusable cloud (nothing is changed then).
        """
        with self._settings():
            return self._update(cloud, weights)

    @contextlib.contextmanager
    def _settings(self):
        """The model's solver settings the tracker asks for (its trial load steps, the
        tolerances of `_set_solve_accuracy`), during the tracker's own solves only: the
        model is the caller's, and a `minimize` or another tracker on it has its own."""
        m, wanted = self.model, dict(self.model_settings)
        if self.trial_load_steps is not None:
            wanted["warm_load_steps"] = self.trial_load_steps
        kept = {k: getattr(m, k) for k in ("warm_load_steps", "adjoint_rtol", "load_rtol")}
        self._own_settings = kept  # the model's own, which the tracker's loosen
        for k, v in wanted.items():
            setattr(m, k, v)
        try:
            yield
        finally:
            for k, v in kept.items():
                setattr(m, k, v)

    def _update(self, cloud, weights=None) -> TrackingStep:
        t0 = time.perf_counter()
        # rank 0's (a file only it can read, or a bad one, raises on every rank)
        points = on_root(self.model.body.comm, load_points, cloud)
        name = str(cloud) if isinstance(cloud, (str, os.PathLike)) else None  # (messages)
        ctl = self.control
        if self.rf is None:
            phi0, g = self._setup(points, weights, name)
            self.setup_time = time.perf_counter() - t0
            z = np.zeros(ctl.size)
            # L-BFGS-B's decrease test is relative to max(|Phi|, 1): with Phi in m^2
            # it would be an absolute, unit-dependent one without this scale
            self.objective_scale = 1.0 / phi0 if phi0 > 0 else 1.0
            if self.rule == "sequence":
                lo, hi = (ctl.to_optimizer(b) for b in self.bounds)
                self.reference = float(np.max(np.abs(_projected(z, g, lo, hi))))
                self.tolerance = self.gtol * self.reference
                self._set_solve_accuracy()
        else:
            self.rf.set_points(points, weights, name=name)
        rf, k = self.rf, self.frames
        evals0, newton0 = rf.evaluations, self.model.newton_iterations
        try:
            step = (self._register_linearised(k, t0) if self.linearised
                    else self._register(k, t0))
        except (ConvergenceError, LinearSolveError) as e:
            # the model's state is a converged one (or is solved anew at the next
            # frame); the next frame starts from the last good control
            nan3 = np.full(3, np.nan)
            nan_n = np.full((self.model.body.n_input, 3), np.nan)
            step = TrackingStep(
                step=k, force=nan3, moment=nan3.copy(), nodal_forces=nan_n,
                displacement=nan_n.copy(), control=np.full(ctl.size, np.nan),
                evaluations=rf.evaluations - evals0, iterations=0,
                newton_iterations=self.model.newton_iterations - newton0,
                time=time.perf_counter() - t0, misfit=np.nan, rms=np.nan,
                reason=f"failed: {e}", converged=False, failed=True, error=str(e))
            log.warning("step %d failed: %s", k, e)
        step.evaluations = rf.evaluations - evals0
        step.newton_iterations = self.model.newton_iterations - newton0
        step.forward_reason = getattr(self.model, "newton_reason", "") or ""
        if self._first_rms is None and not step.failed:
            self._first_rms, self._first_misfit = step.rms, step.misfit
            self._set_solve_accuracy(step.rms)
        self.steps.append(step)
        self.frames += 1
        return step

    def _setup(self, points: np.ndarray, weights=None, name: str | None = None
               ) -> tuple[float, np.ndarray]:
        """The functional on the sequence's first cloud (and its RMS distance at zero
        control); Phi and its gradient at zero."""
        misfit = Misfit(self.model.body, points, weights=weights, name=name,
                        **self.misfit_options)
        ro = self.reduced_operator
        if ro == "auto":  # a sequence amortises the precomputation: whatever the control's
            # size, within the memory budget (one registration's "auto" stops at DENSE_LIMIT)
            ro = self.model.material.is_linear and dense_fits(self.model, self.control.size)
        rf = ReducedFunctional(self.model, self.control, misfit, self.regularisation,
                               reduced_operator=ro)
        phi0, g = rf(np.zeros(self.control.size))
        # kept only once evaluated: a failure here leaves the tracker as it was, so that
        # the next cloud sets the sequence up again rather than run without a threshold
        self.rf = rf
        # the RMS distance at zero control (not sqrt(2 J): that is one only for the l2
        # loss with unit weights), which step.rms is compared with
        self.rms0 = float(misfit.rms())
        self._misfit0 = float(rf.misfit_value(np.zeros(self.control.size)))  # (cached)
        return phi0, g

    def _rebase(self, gn: float, k: int) -> tuple[list[str], bool]:
        """Make ``gn``, the projected gradient at frame k's start, the sequence rule's
        reference if it is more than `RESTART_RATIO` times the reference (see the
        module): the step's warning, and whether the frame is to start from zero."""
        if self.rule != "sequence" or k == 0 or self.reference is None or not (
                gn > RESTART_RATIO * self.reference):
            return [], False
        if (self._first_misfit is not None and self._misfit0 is not None
                and self._misfit0 > SEEN_RATIO**2 * self._first_misfit):
            # the reference cloud showed the deformation: it is the sequence's measure,
            # and a larger pull since is a harder frame, not a better measure (re-based
            # on it, every later frame would stop earlier)
            return [], False
        w = (f"step {k}: this cloud starts far farther from the last control (projected "
             f"gradient {gn:.3g}) than the sequence's first cloud from zero control "
             f"({self.reference:.3g}), which was then no measure of the problem (a cloud of "
             f"the organ at rest?): registered from zero, the stopping threshold now "
             f"{self.gtol:g} x {gn:.3g} = {self.gtol * gn:.3g} instead of {self.tolerance:.3g}")
        log.warning(w)
        self.reference, self.tolerance = gn, self.gtol * gn
        # what else the first cloud set is this one's too: Newton's tolerance (from this
        # frame's fit, as after a first frame) and, in `_first_cloud`, the objective's
        # scale and the RMS distance at zero
        self._first_rms = self._first_misfit = None
        if self.model_settings.pop("load_rtol", None) is not None:
            self.model.load_rtol = self._own_settings["load_rtol"]
        return [w], True

    def _rest_start(self, k: int, c: np.ndarray, phi: float) -> list[str]:
        """Whether frame k is to start from zero rather than from the last control c, at
        which Phi is ``phi``: when the organ at rest fits the cloud better (a frame with
        a wrong estimate, a cloud of something else, a pull that let go). A warm start
        stands for a prior near the last answer, which early stopping keeps; one
        farther from the cloud than no load at all is no prior to keep. The step's
        warning if so (logged)."""
        zero = np.zeros_like(c)
        if not self._toward_rest(k, c) or not np.isfinite(phi):
            return []
        r0, _ = self.control.regularisation(self.regularisation, zero)
        j0 = self.rf.misfit.rest_value(below=phi - r0)
        if not j0 + r0 < phi:
            return []
        w = (f"step {k}: the organ at rest fits this cloud better than the last estimate "
             f"it would start from (Phi {j0 + r0:.3g} against {phi:.3g}): registered from "
             "zero")
        log.warning(w)
        return [w]

    def _linearised_at_rest(self, used: list) -> tuple[np.ndarray, LinearisedFunctional]:
        """A frame's start from zero control in linearised mode: the linearisation there,
        solved from rest (appended to ``used``), the trust region open again."""
        lo, hi = self.bounds
        c = np.clip(np.zeros(self.control.size), lo, hi)
        with self.model.from_rest():
            lin = self._lin = LinearisedFunctional(self.rf, c)
        used.append(lin)
        self._radius = np.inf
        return c, lin

    def _first_cloud(self, rf, c: np.ndarray) -> None:
        """Phi's scale and the RMS distance at c = 0 of a frame registered from zero as
        a first cloud is (rf: Phi or its linearisation at 0, exact there)."""
        phi0, _ = rf.evaluate(c)
        self.objective_scale = 1.0 / phi0 if phi0 > 0 else 1.0
        self._misfit0 = phi0 - self.control.regularisation(self.regularisation, c)[0]
        rf.projections(c)  # (the misfit's distances at zero)
        self.rms0 = float(self.rf.misfit.rms())

    def _set_solve_accuracy(self, rms: float | None = None) -> None:
        """Loosen the nonlinear model's adjoint tolerance (and, given the fit's RMS
        distance, Newton's) to what the sequence rule needs (see the module)."""
        m = self.model
        if self.solve_accuracy is None or m.material.is_linear or self.rule != "sequence":
            return
        rel = min(self.solve_accuracy * self.gtol, 1e-3)
        own = getattr(self, "_own_settings", {})
        wanted = {"adjoint_rtol": max(own.get("adjoint_rtol", m.adjoint_rtol), rel)}
        if rms is not None and np.isfinite(rms) and self.rms0 > 0:
            wanted["load_rtol"] = max(own.get("load_rtol", m.load_rtol),
                                      rel * min(1.0, rms / (2.0 * self.rms0)))
        self.model_settings.update(wanted)  # (called within _settings: applied now too)
        for k, v in wanted.items():
            setattr(m, k, v)

    # -- checkpoints ------------------------------------------------------------------
    def state(self) -> dict:
        """Everything `restore` needs (JSON-friendly): the sequence rule's threshold and
        its reference, the objective's scale, the last good control, the frames so far,
        the first frames' RMS distances and misfits (the re-base and Newton-accuracy
        rules read them), the trust radius of linearised steps, and the tracker's
        ``setup`` (inner product, control size, rule, gtol), which `restore` checks."""
        if self.rf is None:
            raise RuntimeError("no cloud registered yet: nothing to save")
        return {"tolerance": self.tolerance, "reference": self.reference,
                "objective_scale": self.objective_scale, "rms0": self.rms0,
                "current": self.current.tolist(),
                "first_rms": self._first_rms, "steps": self.frames,
                "misfit0": self._misfit0, "first_misfit": self._first_misfit,
                "radius": None if not np.isfinite(self._radius) else self._radius,
                "setup": self._setup_key()}

    def _setup_key(self) -> dict:
        # what a state's threshold and control mean: restored into another tracker they
        # would be read as its own (a nodal threshold 100 times an l2 one's)
        nodes = np.ascontiguousarray(self.control.nodes, dtype=np.int64)  # (input numbers)
        length = getattr(self.control, "length", None)  # (the h1 control's variable)
        return {"inner_product": self.control.inner_product, "control_size": self.control.size,
                "control_nodes": hashlib.sha256(nodes.tobytes()).hexdigest()[:16],
                "length": None if length is None else float(length),
                "rule": self.rule, "gtol": self.gtol}

    def restore(self, state: dict, first_cloud: Cloud, weights: ArrayLike | None = None
                ) -> None:
        """Put the tracker back as it was after some frames, e.g. to resume a run.

        With linearised steps the next frame linearises anew at the restored control,
        where the uninterrupted run may have carried its derivative: the two then agree
        to the stopping rule's accuracy, not to round-off.

        Args:
            state: from `state` (``current`` may come from a later step than the rest,
                and ``steps``, the frames registered so far, with it: the next step's
                number follows them).
            first_cloud: the sequence's first cloud, on which the functional is built
                (as `update` builds it).
            weights: the first cloud's weights, if any.
        """
        missing = {"tolerance", "objective_scale", "current"} - set(state)
        if missing:
            raise ValueError(f"state lacks {sorted(missing)}")
        setup, mine = state.get("setup"), self._setup_key()  # (optional: else not checked)
        if setup is not None and setup != mine:
            differ = {k: (setup.get(k), v) for k, v in mine.items() if setup.get(k) != v}
            raise ValueError("state is another tracker's: " + ", ".join(
                f"{k} {a!r} there, {b!r} here" for k, (a, b) in differ.items()))
        tolerance, scale = state["tolerance"], state["objective_scale"]
        if tolerance is not None and not (np.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"state's tolerance must be finite and > 0, got {tolerance}")
        if not (scale is not None and np.isfinite(scale) and scale > 0):
            raise ValueError(f"state's objective_scale must be finite and > 0, got {scale}")
        current = np.array(state["current"], dtype=float)  # (a copy)
        if current.shape != (self.control.size,) or not np.all(np.isfinite(current)):
            raise ValueError(f"state's control must be {self.control.size} finite values")
        first_rms, frames = state.get("first_rms"), int(state.get("steps", 0))
        if first_rms is not None and not (np.isfinite(first_rms) and first_rms >= 0):
            raise ValueError(f"state's first_rms must be a distance >= 0, got {first_rms}")
        if frames < 0:
            raise ValueError(f"state's steps must be >= 0, got {frames}")
        reference = state.get("reference")
        if reference is not None and not (np.isfinite(reference) and reference >= 0):
            raise ValueError(f"state's reference must be a gradient norm >= 0, got {reference}")
        rms0 = state.get("rms0")
        if rms0 is not None and not (np.isfinite(rms0) and rms0 >= 0):
            raise ValueError(f"state's rms0 must be a distance >= 0, got {rms0}")
        for key in ("misfit0", "first_misfit"):
            v = state.get(key)
            if v is not None and not (np.isfinite(v) and v >= 0):
                raise ValueError(f"state's {key} must be a misfit >= 0, got {v}")
        self._setup(on_root(self.model.body.comm, load_points, first_cloud), weights)
        if state.get("rms0") is not None:  # (a frame registered from zero set it since)
            self.rms0 = float(state["rms0"])
        if state.get("misfit0") is not None:  # (likewise; else the first cloud's)
            self._misfit0 = float(state["misfit0"])
        # (optional: without it no re-base is ruled out)
        self._first_misfit = (None if state.get("first_misfit") is None
                              else float(state["first_misfit"]))
        self.tolerance = None if state["tolerance"] is None else float(state["tolerance"])
        # (optional: without it the first cloud's, as the threshold says)
        self.reference = (float(reference) if reference is not None else
                          None if self.tolerance is None else self.tolerance / self.gtol)
        # the first frame's fit sets Newton's tolerance, as in the uninterrupted run
        self._first_rms = None if first_rms is None else float(first_rms)
        self.model_settings = {}
        with self._settings():  # recorded for the next frames, not left on the model
            self._set_solve_accuracy(self._first_rms)
        self.frames = frames
        self.objective_scale = float(state["objective_scale"])
        self.current = current
        # linearised steps: the next frame linearises at the restored control
        self._lin = self._verified = self._current_state = None
        radius = state.get("radius")
        self._radius = np.inf if radius is None else float(radius)

    def _register(self, k: int, t0: float) -> TrackingStep:
        rf, ctl = self.rf, self.control
        lo, hi = self.bounds
        c0 = np.clip(self.current, lo, hi)
        first = self._first_step(c0) if self.first_step == "gauss-newton" else None
        zero = np.clip(np.zeros_like(c0), lo, hi)
        # (the first step evaluated c0: from the cache)
        phi = rf(ctl.to_optimizer(c0))[0]
        rebased = self._rest_start(k, c0, phi)
        if self.rule == "sequence":
            z0 = ctl.to_optimizer(zero if rebased else c0)
            zlo, zhi = (ctl.to_optimizer(b) for b in (lo, hi))
            more, restart = self._rebase(
                float(np.max(np.abs(_projected(z0, rf(z0)[1], zlo, zhi)))), k)
            rebased = more or rebased  # (a re-based frame is registered from zero, said)
            if restart:  # this cloud is the sequence's first measure: from zero, as one
                self._first_cloud(rf, zero)
        if rebased:  # from zero (either rule)
            c0 = zero
            first = self._first_step(c0) if self.first_step == "gauss-newton" else None
        scaled = None
        a = None if rebased else self._scale(
            k, c0, rf, self.tolerance if self.rule == "sequence" else None)
        if a is not None:
            try:  # taken if Phi is lower there (a nonlinear solve may fail: not taken)
                taken = rf(ctl.to_optimizer(a * c0))[0] < phi
            except ConvergenceError as e:
                taken = False
                log.info("step %d: the scaled start's solve failed (%s)", k, e)
            if taken:
                c0, scaled = a * c0, a
                first = self._first_step(c0) if self.first_step == "gauss-newton" else None
            log.debug("step %d: the start scaled by %.4g%s", k, a, "" if taken else ": not taken")
        # (the inf-norm in both rules, as the linearised frames measure it)
        options = {"gtol": self.gtol, "norm": "inf"} if self.rule == "relative" else {
            "gtol_abs": self.tolerance, "gtol_abs_meaning": self._threshold_meaning(),
            "norm": "inf"}
        res = minimize(rf, c0=c0, bounds=(lo, hi), maxiter=self.maxiter, memory=self.memory,
                       factr=self.factr, first_step=first,
                       objective_scale=self.objective_scale,
                       plausibility=self.plausibility, **options)
        failed_trial = res.reason.startswith("stopped at the last iterate")
        self.current = res.control
        rms = rf.misfit.rms_of(res.misfit)
        if rms is None:  # from the distances at the control (the last evaluation may
            # have been a line-search trial point)
            rf.misfit.surface_value_and_gradient(rf.surface_displacement(res.control))
            rms = rf.misfit.rms()
        return TrackingStep(
            step=k, force=res.force, moment=ctl.moment(res.control, self.moment_point),
            nodal_forces=res.nodal_forces, displacement=res.displacement,
            control=res.control.copy(), evaluations=res.evaluations,
            iterations=res.iterations,
            newton_iterations=0, time=time.perf_counter() - t0, misfit=res.misfit,
            rms=rms, reason=res.reason,
            converged=res.success and not failed_trial, history=res.history,
            warnings=rebased + list(rf.misfit.warnings) + res.warnings, start_scale=scaled)

    def _threshold_meaning(self) -> str:
        """What the sequence's threshold is, said in a stop's reason."""
        return (f"{self.gtol:g} x the reference: the first cloud's projected gradient at "
                "zero load, or a re-based frame's")

    def _register_linearised(self, k: int, t0: float) -> TrackingStep:
        """A frame by trust-region steps on linearisations of Phi (see the module)."""
        rf, ctl = self.rf, self.control
        lo, hi = self.bounds
        zlo, zhi = (ctl.to_optimizer(b) for b in (lo, hi))
        comm = self.model.body.comm
        solves0 = self.model.solves
        c = np.clip(self.current, lo, hi)
        lin = self._lin
        # the linearisations built in this frame, and the one carried from the last
        reused = lin if lin is not None and np.array_equal(lin.c0, c) else None
        used, e_start = [], reused.evaluations if reused is not None else 0
        if reused is None:
            if self._current_state is not None:
                # after a failed frame the model's memory holds other states, from
                # which Newton may fail at c every frame; c's own is an equilibrium
                self.model.start_from(self._current_state, ctl.load(c))
            lin = self._lin = LinearisedFunctional(rf, c)
            used.append(lin)
        elif not lin.exact:  # a carried S: Phi's gradient for this cloud corrects it
            lin = self._lin = lin.rebased(c, rf.evaluate(c)[1])
            used.append(lin)

        def gradient_norm(c, g):
            pg = _projected(ctl.to_optimizer(c), ctl.optimizer_gradient(g), zlo, zhi)
            return float(np.max(np.abs(pg)))

        # the last linearisation built (not carried): its state is known to be stable
        verified = lin if lin.exact else self._verified
        phi, g = lin.evaluate(c)  # Phi and its gradient at c (exact to first order)
        at_rest = self._rest_start(k, c, phi)
        if at_rest:  # from zero, with the threshold as it is
            c, lin = self._linearised_at_rest(used)
            verified = lin
            phi, g = lin.evaluate(c)
        gn = gradient_norm(c, g)
        rebased, restart = self._rebase(gn, k)
        rebased = rebased or at_rest  # (a re-based frame is registered from zero, said)
        if restart:  # this cloud is the sequence's first measure: from zero, as one
            if not at_rest:  # (else at zero already)
                c, lin = self._linearised_at_rest(used)
                verified = lin
            self._first_cloud(lin, c)
            phi, g = lin.evaluate(c)
            gn = gradient_norm(c, g)
        tol = self.tolerance if self.rule == "sequence" else self.gtol * gn
        rule = f"projected gradient below {tol:.3g}" + (
            f" ({self._threshold_meaning()})" if self.rule == "sequence" else "")
        scaled = None
        a = None if rebased else self._scale(k, c, lin, tol)
        ca = None if a is None else a * c
        predicted = phi - lin.evaluate(ca)[0] if ca is not None else 0.0
        if predicted > 0:  # a trial point like the trust region's (see the module)
            try:
                new, value, g_new, why = self._judge(lin, c, ca, phi, predicted, tol,
                                                     gradient_norm)
            except ConvergenceError as e:
                new, why = None, f" (the solve failed: {e})"
            log.debug("step %d: the start scaled by %.4g%s%s", k, a,
                      "" if new is not None else ": not taken", why)
            if new is None:
                self.model.start_from(lin.state, ctl.load(c))
            else:
                new = lin.rebased(ca, g_new) if new is lin else new
                used.append(new)
                lin = self._lin = new
                if lin.exact:
                    verified = lin
                c, scaled = ca, a
                phi, g = lin.evaluate(c)
                gn = gradient_norm(c, g)
        history = [Iteration(0, phi, gn, 0, time.perf_counter() - t0)]
        radius = self._radius  # the trust radius, carried from frame to frame
        reason, converged, iterations, trials = "", False, 0, 0
        # the smoothed restart (see the module), at most once per frame
        restarted, can_restart = False, self.smooth_restart and ctl.inner_product in ("l2", "h1")
        failed = []  # the errors of the solves that failed in a row
        trial_failures = []  # every trial whose solve failed, for the step's warnings
        finish_warnings: list[str] = []
        finish = ""  # why L-BFGS-B on Phi itself finishes the frame, if it does
        while True:
            if gn <= tol:
                at_start = trials == 0 and not restarted
                reason, converged = rule + ((" at the scaled start" if scaled else " at the start")
                                            if at_start else ""), True
                break
            if trials >= MAX_TRIALS:
                new = None if restarted or not can_restart else self._smoothed(k, c, lin.state)
                if new is not None:  # once per frame: from c smoothed, a new trial budget
                    restarted = True
                    used.append(new)
                    lin = self._lin = verified = new
                    c, radius, trials = new.c0.copy(), np.inf, 0
                    failed.clear()
                    phi, g = lin.evaluate(c)
                    gn = gradient_norm(c, g)
                    continue
                finish = f"{MAX_TRIALS} trial points without reaching the tolerance"
                radius = np.inf  # the next frame starts afresh
                break
            # L-BFGS-B on the linearisation, within the trust radius (a box about c)
            box = self._trust_box(c, radius)
            first = (self._first_step(c, lin, box)
                     if self.first_step == "gauss-newton" else None)
            # at most n iterations, n the control's size (see the module), and never
            # past a prediction below zero, which Phi cannot take
            res = minimize(lin, c0=c, maxiter=min(self.maxiter, ctl.size), **box,
                           memory=self.memory, factr=self.factr, first_step=first,
                           objective_scale=self.objective_scale, plausibility=False,
                           bound_checks=False, gtol_abs=tol, norm="inf",
                           callback=_impossible_prediction)
            iterations += res.iterations
            trial, predicted = res.control, phi - res.objective
            if not predicted > 0:
                # no decrease the linearisation resolves (Phi near its round-off floor,
                # or a kink of the misfit): L-BFGS-B on Phi itself finishes the frame
                log.debug("step %d: no decrease on the linearisation (%s); on Phi", k,
                          res.reason)
                finish = "the linearisation gave no decrease"
                break
            trials += 1
            step = self._trust_norm(trial - c)
            attempts = self.model.newton_attempts
            new, why = None, ""
            try:
                new, value, g_new, why = self._judge(lin, c, trial, phi, predicted, tol,
                                                     gradient_norm)
                failed.clear()
            except ConvergenceError as e:
                log.info("step %d: the solve failed at a trial point (%s)", k, e)
                value, why = np.inf, " (the solve failed)"
                failed.append(str(e))
                trial_failures.append(str(e))
                if len(failed) > MAX_FAILED_TRIALS:
                    reason = (f"stopped at the last iterate: the forward solve failed at "
                              f"{len(failed)} trial points in a row ({failed[-1]})")
                    break
            log.debug("step %d, trial %d: %d iterations, predicted decrease %.3g, actual "
                      "%.3g, step %.3g (radius %.3g)%s", k, trials, res.iterations,
                      predicted, phi - value, step, radius, why)
            if new is None and not lin.exact:
                # first the derivative at c itself (and c's stability), then a trial
                exact = LinearisedFunctional(rf, c)
                used.append(exact)
                if exact.stable is not False:
                    lin = self._lin = exact
                    phi, g = lin.evaluate(c)
                    gn = gradient_norm(c, g)
                    continue
                # c, reached with a carried S, is unstable: back to the last verified
                # state, with a radius that excludes c
                log.debug("step %d: unstable state with a carried S; back", k)
                radius = 0.25 * self._trust_norm(c - verified.c0)
                c, lin = verified.c0.copy(), verified
                self._lin = lin
                phi, g = lin.evaluate(c)
                gn = gradient_norm(c, g)
                continue
            if new is None:
                # a poor prediction, a failed solve or an unstable state: the next step
                # stays within a quarter of this one
                radius = 0.25 * step
                if radius <= 1e-12 * max(self._trust_norm(c), 1e-300):
                    trials = MAX_TRIALS  # no step left: L-BFGS-B on Phi finishes
                continue
            if self.model.newton_attempts - attempts > 1:
                # Newton needed load steps: the step went beyond where the state is
                # predicted well enough to be reached directly
                radius = 0.5 * step
            elif phi - value >= 0.75 * predicted and step >= 0.99 * radius:
                radius *= 2.0  # a good prediction up to the trust radius: room to grow
            new = lin.rebased(trial, g_new) if new is lin else new
            used.append(new)
            lin = self._lin = new
            if lin.exact:
                verified = lin
            c = trial
            phi, g = lin.evaluate(c)
            gn = gradient_norm(c, g)
            history.append(Iteration(len(history), phi, gn, self.model.solves - solves0,
                                     time.perf_counter() - t0))
        if finish:
            c_start, reason = c, ""
            try:
                c, reason, converged, extra, finish_warnings = self._finish_on_phi(c, tol)
                iterations += extra
                if not np.array_equal(c, lin.c0):  # at c's own equilibrium, when kept
                    lin = self._lin = LinearisedFunctional(rf, c)
                    used.append(lin)
                    verified = lin
            except ConvergenceError as e:
                # its last iterate could not be solved again (from elsewhere, near a
                # limit point): never a wrong state, nor a failed frame; the frame
                # ends where it started, whose state is known
                log.info("step %d: the last iterate on Phi could not be solved again "
                         "(%s); the frame ends at its start", k, e)
                c, converged = c_start, False
                reason = ((f"{reason}; " if reason else "") + f"its last iterate could not be "
                          f"solved again ({e}), so the frame ends at its starting control")
                self.model.start_from(lin.state, ctl.load(c))
            reason = f"{reason} (finished on Phi: {finish})"
        if restarted:
            reason += f" (from the control smoothed after {MAX_TRIALS} trial points)"
        self.current, self._radius, self._verified = c, radius, verified
        self._current_state = lin.state
        value, grad = lin.evaluate(c)  # also the projections at c, for the RMS distance
        mf = rf.misfit
        rms = mf.rms()
        if comm.size > 1:
            rms = comm.bcast(rms, root=0)
        lin_evals = sum(f.evaluations for f in used) + (
            reused.evaluations - e_start if reused is not None else 0)
        body = self.model.body
        displacement = body.to_input_order(lin.state.reshape(-1, 3))
        warnings = rebased + list(mf.warnings)
        if trial_failures and not converged:
            # why the trials fell short (logged at INFO; routine in a converged frame,
            # whose trust region stepped back from them)
            w = (f"step {k}: the forward solve failed at {len(trial_failures)} of this "
                 f"frame's trial points, whose steps were then shortened (last: "
                 f"{trial_failures[-1]})")
            log.warning(w)  # as L-BFGS-B's own failed trial points are
            warnings.append(w)
        warnings += finish_warnings + bound_warnings(
            ctl.to_optimizer(c), ctl.optimizer_gradient(grad), zlo, zhi)
        if self.plausibility:
            warnings += deformation_warnings(body.input_points, body.input_cells,
                                             np.nan_to_num(displacement),
                                             self.model.material.is_linear)
            if mf.last is not None:
                warnings += outlier_warnings(mf.last["distances"], mf.edge, mf.loss,
                                             mf.weights)
        r, _ = ctl.regularisation(self.regularisation, c)
        return TrackingStep(
            step=k, force=ctl.resultant(c), moment=ctl.moment(c, self.moment_point),
            nodal_forces=ctl.nodal_forces(c), displacement=displacement, control=c.copy(),
            evaluations=0, iterations=iterations, newton_iterations=0,
            time=time.perf_counter() - t0, misfit=value - r, rms=rms, reason=reason,
            converged=converged, history=history, warnings=warnings,
            linearisations=sum(f.exact for f in used), linearised_evaluations=lin_evals,
            restart=restarted, start_scale=scaled)

    def _judge(self, lin: LinearisedFunctional, c: np.ndarray, trial: np.ndarray,
               phi: float, predicted: float, tol: float, gradient_norm
               ) -> tuple[LinearisedFunctional | None, float, np.ndarray, str]:
        """Phi at a trial point of the linearisation ``lin`` at c (Phi(c) = ``phi``), and
        whether it is taken (a trust-region test on the ``predicted`` decrease): the
        linearisation to go on with (``lin`` itself when S is carried to the trial, to be
        rebased there), or None; Phi and its gradient at the trial; why, for the log.
        Raises ConvergenceError when the trial's solve fails."""
        # from c's own state: the model's memory may hold states nearer by load but not
        # by path
        _, g_lin = lin.evaluate(trial)
        self.model.start_from(lin.state, self.control.load(c))
        value, g_new = self.rf.evaluate(trial)  # a nonlinear solve and an adjoint
        if not phi - value >= ACCEPT_RATIO * predicted:
            return None, value, g_new, ""
        if self._carry and gradient_norm(trial, g_new - g_lin) <= tol:
            # S still gives the gradient to within what the stopping rule resolves: it
            # is carried to the trial (no factorisation)
            return lin, value, g_new, " (S carried)"
        new = LinearisedFunctional(self.rf, trial)  # the derivative there, and stability
        if new.stable is False:
            return None, value, g_new, " (an unstable equilibrium: rejected)"
        return new, value, g_new, ""

    def _smoothed(self, k: int, c: np.ndarray, state: np.ndarray
                  ) -> LinearisedFunctional | None:
        """The linearisation at c's traction smoothed at the mesh's scale (see the
        module), its state solved from rest; None, with the model back at ``state``
        (c's equilibrium), when that solve fails or its state is unstable."""
        ctl = self.control
        h = loaded_edge_length(ctl.body)
        # (M + h^2 K) s = M c: the constants are in K's kernel, so the integral of the
        # traction, its resultant, is kept exactly
        smooth = scipy.sparse.linalg.spsolve(
            (ctl.mass + h * h * ctl.surface_stiffness).tocsc(), ctl.mass @ c)
        smooth = np.clip(smooth, *self.bounds)
        try:
            with self.model.from_rest():
                lin = LinearisedFunctional(self.rf, smooth)
            if lin.stable is not False:
                log.info("step %d: %d trial points without reaching the tolerance; from the "
                         "control smoothed at %.3g m (inf-norm change %.3g)", k, MAX_TRIALS, h,
                         float(np.max(np.abs(smooth - c))))
                return lin
        except (ConvergenceError, LinearSolveError) as e:
            log.info("step %d: the smoothed control could not be solved (%s)", k, e)
        self.model.start_from(state, ctl.load(c))
        return None

    def _finish_on_phi(self, c: np.ndarray, tol: float
                       ) -> tuple[np.ndarray, str, bool, int, list[str]]:
        """L-BFGS-B on Phi from c down to the frame's threshold: (control, reason,
        converged, iterations, warnings: its line search's failed solves)."""
        lo, hi = self.bounds
        res = minimize(self.rf, c0=c, bounds=(lo, hi), maxiter=self.maxiter,
                       memory=self.memory, factr=self.factr,
                       objective_scale=self.objective_scale, plausibility=False,
                       bound_checks=False, gtol_abs=tol, norm="inf",
                       gtol_abs_meaning=self._threshold_meaning()
                       if self.rule == "sequence" else None)
        failed_trial = res.reason.startswith("stopped at the last iterate")
        return (res.control, res.reason, res.success and not failed_trial, res.iterations,
                list(res.warnings))

    def _trust_box(self, c: np.ndarray, radius: float) -> dict:
        """The trust region about c, as `minimize`'s bounds: a box in c (each node's
        load change bounded, where the control's own bounds live) for a control that
        takes bounds; for the h1 one, whose optimiser variable z = L^T c is no
        scaling of c, a box in z."""
        lo, hi = self.bounds
        if self.control.takes_bounds:
            return {"bounds": (np.maximum(lo, c - radius), np.minimum(hi, c + radius))}
        z = self.control.to_optimizer(c)
        return {"optimizer_bounds": (z - radius, z + radius)}

    def _trust_norm(self, dc: np.ndarray) -> float:
        """The inf-norm of a control change in the trust region's variable (see
        `_trust_box`)."""
        d = dc if self.control.takes_bounds else self.control.to_optimizer(dc)
        return float(np.max(np.abs(d)))

    def _first_step(self, c0: np.ndarray, rf=None, box=None) -> float | None:
        """Length in z of the Gauss-Newton (point-to-plane) minimiser along -grad of
        ``rf`` (default: the tracker's functional), within ``box`` (`_trust_box`;
        default the tracker's bounds)."""
        rf = self.rf if rf is None else rf
        ctl = self.control
        z0 = ctl.to_optimizer(c0)
        _, g = rf(z0)
        if box is None or "bounds" in box:
            lo, hi = (ctl.to_optimizer(b) for b in (self.bounds if box is None else box["bounds"]))
        else:
            lo, hi = box["optimizer_bounds"]
        pg = _projected(z0, g, lo, hi)
        gn = np.linalg.norm(pg)
        if gn == 0:
            return None
        dz = -pg / gn
        slope, curvature = self._gauss_newton(rf, z0, g, dz)
        if not (curvature > 0 and slope < 0 and np.isfinite(curvature)):
            return None
        return -slope / curvature

    def _gauss_newton(self, rf, z0: np.ndarray, g: np.ndarray, dz: np.ndarray
                      ) -> tuple[float, float]:
        """Phi's slope along dz at z0 (g its gradient there) and the curvature of the
        Gauss-Newton (point-to-plane) model of the misfit along dz, plus the
        regularisation's."""
        ctl = self.control
        # the control evaluated, which may differ from c0 by round-off: its projections
        # and state are the evaluation's
        c0 = ctl.from_optimizer(z0)
        dc = ctl.from_optimizer(dz)
        mf = rf.misfit
        last = rf.projections(c0)  # formed again only if the evaluation's are gone
        du = rf.linearised_surface_response(c0, dc)
        f = mf.triangles[last["triangles"]]
        du_p = np.einsum("jk,jkd->jd", last["barycentric"], du[f])  # the projections' motion
        res = last["projections"] - mf.points
        r = np.linalg.norm(res, axis=1)
        normal = np.divide(res, r[:, None], out=np.zeros_like(res), where=r[:, None] > 0)
        # J = sum(w rho(r)) / m: the Gauss-Newton weights of its loss (rho'(r) / r, 1 for
        # l2), and the count it divides by (the points kept, when trimmed)
        w, _, scale, m = mf.loss_terms(r, mf.weights)
        w = w * scale / m
        slope = float(g @ dz)  # the exact derivative along dz
        curvature = float(w @ np.einsum("jd,jd->j", normal, du_p) ** 2)
        if rf.regularisation is not None:
            curvature += 2 * ctl.regularisation(rf.regularisation, dc)[0]
        return slope, curvature

    def _toward_rest(self, k: int, c: np.ndarray) -> bool:
        """Whether frame k's warm start c can be moved toward rest, as the rest start and
        the scaled start do: a frame after the first, c not zero, and bounds that hold
        rest (they hold c, so then the whole segment)."""
        lo, hi = self.bounds
        return k > 0 and bool(np.any(c)) and not np.any(np.clip(np.zeros_like(c), lo, hi) != 0)

    def _scale(self, k: int, c: np.ndarray, rf, tol: float | None = None) -> float | None:
        """The factor a >= 0 by which the last control c best fits frame k's cloud: the
        Gauss-Newton (point-to-plane) minimiser of Phi along c (rf: Phi or its
        linearisation at c), capped where a c would leave the bounds (which hold c and
        rest, so every a in [0, 1] is admissible). None when ``scale_start`` is off,
        at the first frame, for c = 0 or bounds that exclude rest, and when Phi's slope
        along c is one a projected gradient within ``tol``, the stopping threshold,
        could give (the rule would not see the change; None: always scaled)."""
        if not self.scale_start or not self._toward_rest(k, c):
            return None
        ctl = self.control
        lo, hi = self.bounds
        z0 = ctl.to_optimizer(c)
        _, g = rf(z0)
        slope, curvature = self._gauss_newton(rf, z0, g, z0)
        if not (curvature > 0 and np.isfinite(curvature) and np.isfinite(slope)):
            return None
        if tol is not None and abs(slope) <= tol * np.sum(np.abs(z0)):
            return None  # |g . z| <= |g|_inf |z|_1: within the rule's resolution
        with np.errstate(all="ignore"):  # (inf where c is 0 or the bound infinite)
            top = np.where(c > 0, hi / c, np.where(c < 0, lo / c, np.inf))
        a = float(np.clip(1.0 - slope / curvature, 0.0, np.min(top)))
        # (a = 0 is rest, which fits no better than c: else the rest start had been taken)
        return None if a in (0.0, 1.0) else a

    # -- a sequence -----------------------------------------------------------------
    def run(self, clouds: Iterable, progress: bool | None = None) -> list[TrackingStep]:
        """Update with each cloud in turn (arrays or files); returns the new steps.

        Args:
            clouds: the clouds in order.
            progress: show a tqdm bar; default: when stderr is a terminal.
        """
        # taken one at a time, as they come (a camera's generator may reuse its buffer,
        # or never end): a list would wait for all of them
        if progress is None:
            progress = sys.stderr.isatty()
        bar = None
        if progress:
            from tqdm import tqdm

            total = len(clouds) if hasattr(clouds, "__len__") else None
            bar = tqdm(total=total, unit="cloud", desc="tracking")
        out = []
        try:
            for cloud in clouds:
                step = self.update(cloud)
                out.append(step)
                if bar is not None:
                    name = os.path.basename(os.fspath(cloud)) if isinstance(
                        cloud, (str, os.PathLike)) else f"step {step.step}"
                    bar.set_postfix_str(f"{name} |F| {np.linalg.norm(step.force):.3g} N")
                    bar.update()
        finally:
            if bar is not None:
                bar.close()
        return out


class TrackingError(RuntimeError):
    """A cloud `track` could not register (unreadable, refused): the steps before it are
    in ``steps``, its index in ``index``, the error itself in ``__cause__``."""

    def __init__(self, message: str, steps: list[TrackingStep], index: int):
        super().__init__(message)
        self.steps, self.index = steps, index


def track(model: ForwardModel, control: Control, clouds: Iterable, progress: bool | None = None,
          **options) -> list[TrackingStep]:
    """Track a force over clouds (arrays or files, in order): `Tracker` (options) then run.

    Raises:
        TrackingError: on a cloud that cannot be registered, with the steps before it (a
            failed solve is a step, reported in it, not an error).
    """
    tracker = Tracker(model, control, **options)
    try:
        return tracker.run(clouds, progress=progress)
    except Exception as e:
        k = len(tracker.steps)  # (every cloud registered is a step, a failed solve too)
        try:
            cloud = clouds[k]
        except Exception:  # noqa: BLE001 - a generator, a mapping: no name to give
            cloud = None
        name = os.fspath(cloud) if isinstance(cloud, (str, os.PathLike)) else f"cloud {k}"
        raise TrackingError(f"{name} (step {k}): {e}; the {k} steps before it are in this "
                            "error's steps", list(tracker.steps), k) from e


__all__ = ["FIRST_STEPS", "RULES", "SOLVE_ACCURACY", "Tracker", "TrackingError", "TrackingStep",
           "track"]
