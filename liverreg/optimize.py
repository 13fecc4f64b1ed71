"""The outer loop: L-BFGS-B on the reduced functional, with bounds and warm starts."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike

from .checks import body_size, bound_warnings, deformation_warnings, format_length, outlier_warnings
from .control import Control, node_vector
from .forward import ConvergenceError
from .reduced import ReducedFunctional

log = logging.getLogger("liverreg")


@dataclass
class Iteration:
    """One row of the optimisation history."""

    iteration: int
    objective: float
    gradient_norm: float  # of the projected gradient in the optimiser's variable
    evaluations: int
    time: float  # seconds since the start of the run


@dataclass
class RegistrationResult:
    """What a registration found.

    Attributes:
        control: the optimal control (traction or nodal forces, see `Control`).
        force: resultant force (N) of the control.
        displacement: (n_input, 3) displacement in the node order of the input file
            (None from a run asked not to form it, ``minimize(displacement=False)``).
        nodal_forces: (n_input, 3) nodal loads in input order.
        objective, misfit: Phi and J at the control.
        reason: why it stopped; ``success`` is True when on a convergence criterion.
        iterations, evaluations: L-BFGS-B iterations and evaluations of Phi.
        history: one `Iteration` per iteration (the first is the starting point).
        time: wall-clock seconds of the run.
    """

    control: np.ndarray
    force: np.ndarray
    displacement: np.ndarray | None
    nodal_forces: np.ndarray
    objective: float
    misfit: float
    reason: str
    success: bool
    iterations: int
    evaluations: int
    time: float
    history: list[Iteration] = field(default_factory=list)
    #: sentences a careful user should read (active bounds, implausible
    #: displacement or strain, inverted elements); also logged as warnings
    warnings: list[str] = field(default_factory=list)


#: on a forward failure at a trial point, tell L-BFGS-B the point is bad (a value
#: above the last iterate's) so that its line search backtracks, rather than stop
BACKTRACK_ON_FAILURE = True
#: failed trial points in a row after which the run stops at the last iterate
MAX_FAILED_TRIALS = 10
#: an RMS distance below this times the body's size is round-off: a cloud fitted to it
#: is converged, whatever L-BFGS-B's line search says (about 2e-14 m on a 10 cm body)
ROUND_OFF = 1e3 * np.finfo(float).eps


class _Converged(Exception):
    pass


class _Failed(Exception):
    pass


#: what ``bounds=`` takes: None, a maximal intensity, or a pair (lower, upper), see
#: `control_bounds`
Bounds = float | tuple | None


def control_bounds(control: Control, bounds: Bounds,
                   zone_weights: ArrayLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds on the control from a user's specification.

    Args:
        bounds: None (unbounded), a number M (every component in [-M, M]), a pair
            (lower, upper) of numbers, of 3-vectors (per component) or of arrays
            of the control's size or shape (n_nodes, 3); None for one side of the
            pair leaves that side unbounded.
        zone_weights: optional weights >= 0 per control node (n_nodes,), or per
            input node (n_input,), multiplying both bounds: a node of weight 0
            carries no load, one of weight 0.5 half the maximal intensity.
    """
    lo, hi = _bounds(control, bounds)
    if zone_weights is not None:
        w = np.asarray(zone_weights, dtype=float).ravel()
        if w.shape == (control.body.n_input,):
            w = w[control.nodes]
        if w.shape != (len(control.nodes),) or np.any(~np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"zone_weights must be {len(control.nodes)} (control nodes) or "
                             f"{control.body.n_input} (input nodes) finite values >= 0")
        w3 = np.repeat(w, 3)
        # 0 * inf is nan: an unbounded side stays unbounded unless the weight is 0
        lo = np.where(w3 == 0, 0.0, lo * np.where(w3 == 0, 1.0, w3))
        hi = np.where(w3 == 0, 0.0, hi * np.where(w3 == 0, 1.0, w3))
    if not control.takes_bounds and (np.any(np.isfinite(lo)) or np.any(np.isfinite(hi))):
        raise ValueError(f"the {control.inner_product} control takes no bounds nor zone "
                         "weights: they are not simple bounds in its optimiser's variable")
    return lo, hi


def _bounds(control, bounds) -> tuple[np.ndarray, np.ndarray]:
    n = control.size
    if bounds is None:
        return np.full(n, -np.inf), np.full(n, np.inf)
    if isinstance(bounds, np.ndarray) and bounds.ndim >= 1:
        bounds = list(bounds)  # an array of two rows is a pair too
    if not isinstance(bounds, (tuple, list)):  # (np.ndim of a ragged pair would raise)
        if np.ndim(bounds) != 0:
            raise ValueError("bounds must be a number or a pair (lower, upper)")
        M = float(bounds)
        if not M >= 0:
            raise ValueError(f"a maximal intensity must be >= 0, got {bounds}")
        return np.full(n, -M), np.full(n, M)
    if len(bounds) != 2:
        raise ValueError("bounds must be a number or a pair (lower, upper)")

    def expand(b, none):
        if b is None:  # no bound on that side
            return np.full(n, none)
        b = np.asarray(b, dtype=float)
        if b.size == 1:
            return np.full(n, float(b.ravel()[0]))
        flat = node_vector(b, n // 3)  # (None for a (3, k) block: read component-major)
        if flat is not None and flat.size == 3:
            return np.tile(flat, n // 3)
        if flat is not None and flat.size == n:
            return flat.copy()
        raise ValueError(f"a bound has shape {b.shape}; give a number, 3 values (x, y, z), "
                         f"{n} values or ({n // 3}, 3), a row per control node")

    lo, hi = expand(bounds[0], -np.inf), expand(bounds[1], np.inf)
    if np.any(lo > hi) or np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise ValueError("lower bounds must not exceed upper bounds")
    return lo, hi


def _projected(z, g, lo, hi):
    pg = g.copy()
    pg[(z <= lo) & (g > 0)] = 0.0
    pg[(z >= hi) & (g < 0)] = 0.0
    return pg


def minimize(rf: ReducedFunctional, c0: np.ndarray | None = None, bounds: Bounds = None,
             zone_weights: ArrayLike | None = None, gtol: float = 5e-4, maxiter: int = 200,
             maxfun: int | None = None,
             callback: Callable[[Iteration], str | None] | None = None, verbose: bool = False,
             gtol_abs: float | None = None, gtol_abs_meaning: str | None = None,
             memory: int = 10, factr: float = 1e-15 / np.finfo(float).eps,
             norm: str = "l2", first_step: float | None = None,
             objective_scale: float = 1.0, plausibility: bool = True,
             bound_checks: bool = True, displacement: bool = True,
             optimizer_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> RegistrationResult:
    """Minimise Phi with L-BFGS-B.

    Args:
        rf: the reduced functional.
        c0: starting control (warm start), zero by default.
        bounds, zone_weights: the admissible set, see `control_bounds`; c0 is
            clipped into it.
        gtol: stop when the projected gradient's norm falls below ``gtol`` times
            that at the start of this run (the relative rule).
        maxiter, maxfun: limits on iterations and evaluations.
        callback: called with each `Iteration` as it is recorded; when it returns
            a non-empty string the run stops there, successfully, with that string
            as the reason (e.g. a discrepancy-principle stop).
        verbose: log each iteration at INFO level on the ``liverreg`` logger.
        gtol_abs: when given, stop instead when the projected gradient's norm is
            below this absolute value (the rule of a sequence, see `Tracker`).
        gtol_abs_meaning: what ``gtol_abs`` is, said after it in the stop's reason (a
            bare number in L-BFGS-B's scaled variable says nothing to a reader).
        memory: L-BFGS-B's number of stored corrections (``maxcor``).
        factr: L-BFGS-B's relative decrease tolerance in units of machine epsilon
            (the paper uses 10); the default all but disables it.
        norm: ``"l2"`` or ``"inf"``: the norm of the projected gradient in both rules.
        first_step: length, in the variable z that L-BFGS-B sees, of its first trial
            step (None: L-BFGS-B's own, a step of length 1 whatever the problem's
            scale). Implemented by scaling the variable; later steps are scale-free.
        objective_scale: L-BFGS-B is given Phi times this (> 0). Only its decrease
            test (``factr``, relative to max(|Phi|, 1)) depends on it: a scale of
            1/Phi(0) makes that test independent of the units (J is in m^2).
        plausibility: check the displacement and strain of the answer (`checks`;
            tens of ms on a liver mesh) and put what is doubtful in ``warnings``.
        bound_checks: warn when bounds are active at the answer (off for a run whose
            bounds are a solver's own, e.g. a trust region).
        displacement: form the answer's displacement (False: None in the result, for a
            run whose answer is not kept; with a precomputed response such a run then
            writes nothing to the model, so that several can run at once on threads,
            as the cross-validation's folds do). False needs ``plausibility=False``.
        optimizer_bounds: (lower, upper) bounds on L-BFGS-B's variable z itself, used
            instead of ``bounds`` (a trust region's box about a point in the control's
            own inner product, which for `SobolevControl` is no box in c); the
            starting point is clipped into them.

    Returns:
        A `RegistrationResult`.
    """
    if not gtol > 0:
        raise ValueError(f"gtol must be > 0, got {gtol}")
    if plausibility and not displacement:
        raise ValueError("plausibility checks the displacement: it needs displacement=True")
    if gtol_abs is not None and not gtol_abs > 0:
        raise ValueError(f"gtol_abs must be > 0, got {gtol_abs}")
    if norm not in ("l2", "inf"):
        raise ValueError(f"norm must be 'l2' or 'inf', got {norm!r}")
    if int(memory) < 1 or not factr > 0:
        raise ValueError(f"memory must be >= 1 and factr > 0, got {memory}, {factr}")
    order = 2 if norm == "l2" else np.inf
    if int(maxiter) < 1:
        raise ValueError(f"maxiter must be >= 1, got {maxiter}")
    if maxfun is not None and int(maxfun) < 1:
        raise ValueError(f"maxfun must be >= 1 (or None), got {maxfun}")
    if not (hasattr(rf, "control") and hasattr(rf, "evaluate")):
        raise TypeError(f"minimize takes a ReducedFunctional (or a functional like it), got "
                        f"{type(rf).__name__}")
    if not (np.isfinite(objective_scale) and objective_scale > 0):
        raise ValueError(f"objective_scale must be finite and > 0, got {objective_scale}")
    if first_step is not None and not (np.isfinite(first_step) and first_step > 0):
        raise ValueError(f"first_step must be finite and > 0, got {first_step}")
    ctl = rf.control
    clo, chi = control_bounds(ctl, bounds, zone_weights)
    c0 = np.zeros(ctl.size) if c0 is None else ctl.check(c0)
    c0 = np.clip(c0, clo, chi)
    if optimizer_bounds is None:
        lo, hi = ctl.to_optimizer(clo), ctl.to_optimizer(chi)
        z0 = ctl.to_optimizer(c0)
    else:
        lo, hi = (np.asarray(b, dtype=float) for b in optimizer_bounds)
        if lo.shape != (ctl.size,) or hi.shape != (ctl.size,) or np.any(lo > hi):
            raise ValueError(f"optimizer_bounds must be two arrays of {ctl.size} values, "
                             "lower <= upper")
        z0 = np.clip(ctl.to_optimizer(c0), lo, hi)
    start_evals, t0 = rf.evaluations, time.perf_counter()
    history: list[Iteration] = []
    state = {"z": z0}

    def record(z):
        value, g = rf(z)
        gn = float(np.linalg.norm(_projected(z, g, lo, hi), ord=order))
        it = Iteration(len(history), value, gn, rf.evaluations - start_evals,
                       time.perf_counter() - t0)
        history.append(it)
        state["z"], state["g"] = np.array(z), np.array(g)
        if verbose:
            log.info("it %3d  Phi %.6e  |g| %.3e  evals %d", it.iteration, value, gn,
                     it.evaluations)
        stop = callback(it) if callback is not None else None
        if not stop:  # None, False, 0, np.False_: go on
            stop = None
        elif not isinstance(stop, str):  # a True would stop the run with the reason "True"
            raise TypeError("a minimize callback returns None (go on) or a string (the reason "
                            f"it stops the run), got {stop!r}")
        return gn, stop

    g0, stop0 = record(z0)
    tol = gtol * g0 if gtol_abs is None else gtol_abs
    rule = (f"relative projected gradient below {gtol:g}" if gtol_abs is None
            else f"projected gradient below {gtol_abs:.3g}"
            + (f" ({gtol_abs_meaning})" if gtol_abs_meaning else ""))
    reason, success = "", False
    trial_warnings: list[str] = []
    if g0 == 0.0:
        reason, success = "the starting point is stationary", True
    elif stop0:
        reason, success = str(stop0), True
    elif gtol_abs is not None and g0 <= tol:
        reason, success = rule + " at the start", True
    else:
        # L-BFGS-B sees zeta = z / sigma: its first step is 1/|g| along -g (unit length)
        # or, when every variable is boxed, -g itself (length sigma^2 |g_z|)
        sigma = 1.0
        if first_step is not None:
            gz = np.linalg.norm(_projected(z0, state["g"], lo, hi))  # recorded at z0
            boxed = bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
            sigma = np.sqrt(first_step / gz) if boxed else first_step
        zeta0 = z0 / sigma
        zeta_lo, zeta_hi = lo / sigma, hi / sigma  # L-BFGS-B's bounds

        def to_z(zeta):  # exactly z0 at the start, so that the cache answers there
            if np.array_equal(zeta, zeta0):
                return z0
            # on L-BFGS-B's bound is on the bound: sigma * (lo / sigma) can miss lo by a
            # rounding, inside, where the projected gradient keeps the component
            return np.where(zeta <= zeta_lo, lo, np.where(zeta >= zeta_hi, hi, sigma * zeta))

        def cb(zk):
            gn, stop = record(to_z(zk))
            if stop:
                raise _Converged(str(stop))
            if gn <= tol:
                raise _Converged(rule)

        failures = {"count": 0, "in_a_row": 0, "last": "", "points": [], "iterate": 0}

        def fun(zeta):
            z = to_z(zeta)
            try:
                value, g = rf(z)
            except ConvergenceError as e:
                failures["count"] += 1
                failures["in_a_row"] += 1
                failures["last"] = str(e)
                failures["points"].append(np.array(z))
                failures["iterate"] = len(history)  # during the search from this iterate on
                if not BACKTRACK_ON_FAILURE or failures["in_a_row"] > MAX_FAILED_TRIALS:
                    raise _Failed(str(e)) from e
                # a failed point, for L-BFGS-B: higher than the last accepted iterate,
                # with its slope, so that the line search shrinks the step (never a
                # converged state: the callback only records accepted iterates)
                log.info("forward solve failed at a trial point; backtracking (%s)", e)
                return (objective_scale * 2.0 * max(history[-1].objective, 1e-300),
                        (objective_scale * sigma) * state["g"])
            failures["in_a_row"] = 0
            return objective_scale * value, (objective_scale * sigma) * g

        options = {"maxiter": int(maxiter), "gtol": 0.0, "ftol": factr * np.finfo(float).eps,
                   "maxcor": int(memory)}
        if maxfun is not None:
            options["maxfun"] = int(maxfun)
        try:
            res = scipy.optimize.minimize(fun, zeta0, jac=True, method="L-BFGS-B",
                                          bounds=scipy.optimize.Bounds(zeta_lo, zeta_hi),
                                          callback=cb, options=options)
            reason = res.message if isinstance(res.message, str) else res.message.decode()
            # L-BFGS-B's own tests (no relative decrease left, factr) are a convergence
            success = reason.startswith("CONVERGENCE")
            if "ITERATIONS REACHED LIMIT" in reason:  # (said in words, scipy's kept)
                reason = (f"the iteration limit ({int(maxiter)}) was reached before the "
                          f"stopping rule: not converged (L-BFGS-B: {reason})")
            elif "EVALUATIONS EXCEEDS LIMIT" in reason:
                reason = (f"the evaluation limit ({options.get('maxfun', 15000)}) was reached "
                          f"before the stopping rule: not converged (L-BFGS-B: {reason})")
            # L-BFGS-B may stop between callbacks (limits, an abnormal line search):
            # its x is kept when it is a computed state no worse than the last iterate
            zx = to_z(res.x)
            if not np.array_equal(zx, state["z"]) and not any(
                    np.array_equal(zx, f) for f in failures["points"]):
                try:
                    value, _ = rf(zx)
                except ConvergenceError:
                    value = np.inf
                if value <= history[-1].objective:
                    record(zx)
            if success and failures["count"] and failures["iterate"] >= len(history) - 1:
                # L-BFGS-B's decrease test right after failed trials: the steps shrank
                # because the model fails there, not because a minimum was reached
                success = False
                reason = (f"stalled: the forward solve failed at trial points of the last "
                          f"line search, so L-BFGS-B's steps shrank ({reason}); the last "
                          "iterate is kept")
            if not success and reason.startswith("ABNORMAL"):
                reason = (f"L-BFGS-B stopped abnormally ({reason}: its line search found no "
                          "decrease); the best iterate is kept")
        except _Converged as e:
            reason, success = str(e), True
        except _Failed as e:
            reason = f"stopped at the last iterate: the forward solve failed at a trial point ({e})"
        if failures["count"]:
            w = (f"the forward solve failed at {failures['count']} trial point(s) of the line "
                 f"search, which backtracked from them (last: {failures['last']})")
            log.warning(w)
            trial_warnings.append(w)

    z = state["z"]
    c = ctl.from_optimizer(z)
    c = np.clip(c, clo, chi)  # undo rounding of z / scale at an active bound
    value, grad = rf.evaluate(c)
    body = rf.model.body
    if not success and reason.startswith("L-BFGS-B stopped abnormally"):
        # a cloud fitted to round-off (one on the undeformed surface, say): its gradient
        # is round-off too, where no line search finds a decrease; nothing is left to do
        rms = float(np.sqrt(np.mean(rf.projections(c)["distances"] ** 2)))
        floor = ROUND_OFF * body_size(body.input_points)
        if rms <= floor:
            reason, success = ("the cloud is fitted to round-off (RMS distance "
                               f"{format_length(rms)} <= {format_length(floor)})"), True
    if displacement:
        displacement = body.to_input_order(rf.displacement(c).x.array.reshape(-1, 3))
    else:
        displacement = None
    warnings = trial_warnings + (bound_warnings(
        ctl.to_optimizer(c), ctl.optimizer_gradient(grad), lo, hi) if bound_checks else [])
    if plausibility:
        warnings += deformation_warnings(body.input_points, body.input_cells,
                                         np.nan_to_num(displacement), rf.model.material.is_linear)
        last = rf.projections(c)
        warnings += outlier_warnings(last["distances"], rf.misfit.edge, rf.misfit.loss,
                                     rf.misfit.weights)
    return RegistrationResult(
        control=c, force=ctl.resultant(c),
        displacement=displacement,
        nodal_forces=ctl.nodal_forces(c), objective=value, misfit=rf.misfit_value(c),
        reason=reason, success=success, iterations=len(history) - 1,
        evaluations=rf.evaluations - start_evals, time=time.perf_counter() - t0,
        history=history, warnings=warnings)
