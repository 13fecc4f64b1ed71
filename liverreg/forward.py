"""The direct model: static equilibrium F(u) = b of an elastic body, and its adjoint.

The internal force F(u) is the derivative of the strain energy (UFL), the tangent
its derivative again. The external load b is a vector of nodal forces: dead loads
(body force, traction on the loaded zone) assembled once, plus whatever the
control puts on the loaded nodes, so tractions and plain nodal forces share one
code path. PETSc does the solving: a factorisation reused for every right-hand
side and for the adjoint when the model is linear; otherwise Newton's method with
automatic load stepping: PETSc's SNES (see `ForwardModel`) with full Newton
steps (or a line search on the potential energy), and the Newton and adjoint
systems solved by GMRES with a lagged factorisation of the tangent as
preconditioner and the exact tangent applied matrix-free, refactorised when the
extra GMRES iterations have cost as much as a factorisation.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import time
import weakref
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from . import _compat
from .materials import Material
from .mesh import Body

log = logging.getLogger("liverreg")

#: MUMPS's INFOG(1) codes of a workspace that its analysis estimated too small
#: (real, integer, solve-phase and out-of-core workspaces)
MUMPS_WORKSPACE_ERRORS = (-8, -9, -11, -12, -14, -15)
#: Direct solver defaults: MUMPS Cholesky, overridable through ``petsc_options``.
LINEAR_SOLVER = {"ksp_type": "preonly", "pc_type": "cholesky",
                 "pc_factor_mat_solver_type": "mumps"}
#: PETSc SNES defaults of ``nonlinear_solver="newton"``: Newton (the line search is
#: ``line_search``'s, the full step by default, with load stepping as the safeguard),
#: GMRES on the matrix-free tangent preconditioned by a lagged factorisation.
#: MUMPS's symmetric factorisation (LDL^T with pivoting: the tangent may be
#: indefinite away from equilibrium) costs about 0.75 of its LU on the liver.
#: (CHOLMOD's Cholesky back-substitutes faster, 2.5 against 4.5 ms on the liver,
#: but needs a positive definite tangent, and the update time measured no shorter.)
NEWTON = {"snes_type": "newtonls", "snes_rtol": 1e-10,
          "snes_atol": 0.0, "snes_stol": 0.0, "snes_max_it": 30,
          "snes_divergence_tolerance": -1.0,
          "ksp_type": "gmres", "ksp_gmres_restart": 100, "pc_type": "cholesky",
          "pc_factor_mat_solver_type": "mumps"}
#: PETSc SNES defaults of ``nonlinear_solver="snes-direct"`` (plain SNES): line search
#: on the residual norm, a fresh LU every step.
DIRECT_NEWTON = {"snes_type": "newtonls", "snes_linesearch_type": "bt", "snes_rtol": 1e-10,
                 "snes_atol": 0.0, "snes_stol": 0.0, "snes_max_it": 30,
                 "ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
NONLINEAR_SOLVERS = ("newton", "snes-direct")
#: GMRES iterations of one Newton or adjoint solve at most (more when
#: ``refactor_iterations`` is given and large): past that many, a solve costs
#: about a factorisation (15-25 iterations on the 3829-node liver)
GMRES_MAX_IT = 20
#: values in one block of a multi-right-hand-side solve (64 MB of dense columns;
#: `ForwardModel.sensitivity`, and the blocks `ReducedFunctional` gives it)
BLOCK_ENTRIES = 2**23
#: the rent-or-buy threshold counted, not timed (``refactor_iterations=None``): a
#: factorisation (with its assembly) costs about REFACTOR_ITERATIONS GMRES iterations
#: when the factor has REFACTOR_DENSITY flops per entry (the 3829-node liver: timed as
#: the solver runs, 12-32, median 18.5), and the ratio grows as the cube root of that
#: density (the front size: timed on meshes of 8k-50k dofs, 23 at 270 flops per entry
#: to 41-43 at 1500; the dense kernels speed up as the fronts grow)
REFACTOR_ITERATIONS = 20.0
REFACTOR_DENSITY = 350.0
#: a Newton attempt of ``"newton"`` that starts within this relative residual of
#: equilibrium (the residual over the load) is abandoned when its residual exceeds
#: the starting one after the first step (see `ForwardModel`, ``"newton"``)
WARM_START_RESIDUAL = 0.1
#: ``line_search`` of ``"newton"``: SNES line search types
LINE_SEARCHES = {"energy": "bt", "basic": "basic"}

_prefixes = itertools.count()


class ConvergenceError(RuntimeError):
    """The nonlinear solve did not converge, even with load stepping."""


class LinearSolveError(RuntimeError):
    """The direct solver failed (e.g. a factorisation error), even after a retry."""


def _set_options(prefix: str, options: dict) -> None:
    opts = PETSc.Options()
    for k, v in options.items():
        # ("-ksp_type", as on a command line, is the option ksp_type)
        opts[prefix + k.lstrip("-")] = "" if v is None else v


#: options of ``nonlinear_solver="newton"`` that the model sets itself (refused)
MODEL_OWN_OPTIONS = ("ksp_rtol", "ksp_atol", "ksp_max_it", "ksp_pc_side", "ksp_norm_type",
                     "snes_stol")


def _right_preconditioned(ksp_type: str) -> bool:
    """Whether PETSc's Krylov method ``ksp_type`` takes right preconditioning on the
    unpreconditioned norm (set up on a 1 x 1 system to see)."""
    A = PETSc.Mat().createAIJ((1, 1), nnz=1, comm=PETSc.COMM_SELF)
    A.setValue(0, 0, 1.0)
    A.assemble()
    ksp = PETSc.KSP().create(PETSc.COMM_SELF)
    try:
        ksp.setOperators(A)
        ksp.setType(ksp_type)
        ksp.getPC().setType("none")
        ksp.setPCSide(PETSc.PC.Side.RIGHT)
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setUp()
        return True
    except PETSc.Error:
        return False
    finally:
        ksp.destroy()
        A.destroy()


def _weakly(method: Callable) -> Callable:
    """A PETSc callback that does not keep its model alive: the garbage collector does
    not see references held by PETSc objects, so a cycle through them (model -> SNES ->
    callback -> model) would never be freed."""
    ref = weakref.WeakMethod(method)

    def call(*args, **kwargs):
        bound = ref()
        return _recording(bound.__self__, bound, *args, **kwargs)

    return call


def _recording(model, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` inside a PETSc callback, its error kept on the model for
    `_raising`."""
    try:
        return fn(*args, **kwargs)
    except BaseException as e:
        model._callback_error = e
        raise


@contextlib.contextmanager
def _raising(model):
    """Raise what a Python callback raised inside a PETSc solve: newer petsc4py (Debian
    13's) turns it into a PETSc.Error (code -1), which no caller expects (a
    LinearSolveError from a factorisation in a Jacobian callback, say)."""
    model._callback_error = None
    try:
        yield
    except PETSc.Error:
        e, model._callback_error = model._callback_error, None
        if e is not None:
            raise e from None
        raise


def _release(prefix: str, objects: list) -> None:
    """Destroy a model's PETSc objects and free its slots in PETSc's options table
    (bounded in PETSc 3.18: a process that builds hundreds of models would run out)."""
    for o in objects:
        o.destroy()
    opts = PETSc.Options()
    for k in list(opts.getAll()):
        if k.startswith(prefix):
            opts.delValue(k)


class _TangentAction:
    """PETSc Python matrix: y = K(u) x with the tangent at the model's current state.

    The tangent form's action is assembled (about one residual's cost) instead of
    the matrix (15 times more on the liver, most of it PETSc's insertion); the
    Dirichlet rows and columns are those of the assembled tangent: identity rows,
    zero columns, so the operator is symmetric like the matrix it stands for.
    """

    def __init__(self, model: ForwardModel):
        self.model = weakref.proxy(model)  # (see `_weakly`)

    def mult(self, mat, x, y) -> None:
        _recording(self.model, self._mult, x, y)

    def _mult(self, x, y) -> None:
        m = self.model
        m._du.x.array[: len(m.free)] = np.where(m.free, x.array_r, 0.0)
        _compat.ghost_update_forward(m._du_vec)
        with m._Kd.localForm() as loc:
            loc.set(0.0)
        fem_petsc.assemble_vector(m._Kd, m._action)
        _compat.ghost_update_reverse(m._Kd)
        y.array[:] = np.where(m.free, m._Kd.array_r, x.array_r)
        m.tangent_actions += 1


class ForwardModel:
    """Static equilibrium of a body under nodal loads, with its adjoint.

    For a nonlinear material, ``nonlinear_solver="newton"`` (the default) is
    PETSc's SNES (``newtonls``) set up for the minimisation of the potential
    energy (`NEWTON`):

    * the full Newton step by default (``line_search="basic"``, see there), with
      load stepping as the safeguard; or, with ``line_search="energy"``, SNES's
      ``bt`` line search on the energy, set
      as SNES's objective (Armijo backtracking, full step first, the residual as
      the energy's slope): the energy is what Newton's step decreases for a
      hyperelastic body, while the residual norm, a poor merit function for a
      nearly incompressible one, makes a norm-based line search cut good steps
      to a tenth (19 iterations instead of 5 from zero on the phantom liver,
      measured with exact Newton steps).
      Among SNES's line searches, measured from zero on the phantom: bt on the
      energy 7 iterations, ``cp`` 8, ``l2`` 8, ``basic`` 6;
    * each Newton system, and the adjoint system, is solved by GMRES (right
      preconditioned, so on the true residual) on the tangent applied
      matrix-free at the Newton iterate (a PETSc Python matrix), preconditioned
      by a factorisation of the tangent at an earlier state (a "lagged" one,
      kept with ``PC.setReusePreconditioner``). Nearby states (successive Newton
      iterates, the evaluations of a registration, the clouds of a sequence)
      have nearby tangents, so GMRES needs a few iterations, each a fraction of
      a factorisation's cost. The factorisation is renewed by the rent-or-buy
      rule (see ``refactor_iterations``): once the GMRES iterations that the
      lagged factorisation has cost beyond a fresh one's (one per solve) add up
      to what a factorisation costs, counted from the factor's size, the tangent is
      reassembled and refactorised at the state of the next solve (a solve
      that fails within `GMRES_MAX_IT` iterations has its last iterate as the
      step, and the next one a fresh factorisation);
    * the Newton systems are solved inexactly (set in SNES's update hook), to a
      relative residual eta = ||F|| / ||load||, which keeps Newton's quadratic
      convergence, and at most 1e-3: with a lagged factorisation GMRES gains
      about a decade per iteration, so a tighter solve costs an iteration or two
      while a looser one costs Newton iterations (from zero on the phantom: 9
      at 0.1, 7 at 1e-3; SNES's Eisenstat-Walker ``snes_ksp_ew`` instead: 123
      iterations, load steps included); the adjoint one to ``adjoint_rtol``.

    * an attempt that starts near equilibrium (residual at most
      `WARM_START_RESIDUAL` of the load: a remembered equilibrium or the secant
      predictor for a nearby load) is abandoned (SNES reason -9, diverged) when
      its residual exceeds the starting one after the first step, and load
      stepping, or the optimiser's backtracking, takes over: from such a start,
      full Newton steps that converge decrease the residual from the second on (the
      first may raise it while the energy falls: a warm solve of the liver went
      0.01 -> 0.014 -> 4e-6 -> 1e-9 N, which the test at the first step had turned
      into 7 load-stepped iterations instead of 3), while at loads near a stability limit
      of the body (the tangent indefinite, MUMPS reporting a negative pivot) they
      cycle, the residual going up and down for all ``snes_max_it`` iterations.
      Measured on two such trial points of the published neo-Hookean s4 (load
      differences of 0.7 and 5.6 % from an equilibrium): 246 and 283 Newton
      iterations (18 and 28 s) to fail before, 38 and 41 (3 and 4 s) with the
      test. From rest (a residual equal to the load) the test is off: there a
      first full step often overshoots and the next ones converge (6 iterations
      on the phantom liver; 117 with the test applied).

    ``nonlinear_solver="snes-direct"`` is plain SNES: ``bt`` on the residual norm,
    every step's tangent factorised afresh (`DIRECT_NEWTON`).
    Both stop on ``snes_rtol`` or on an absolute residual: the largest of
    ``snes_atol``, ``load_rtol`` times the load, and a round-off floor.

    Args:
        body: the body, with a non-empty ``fixed`` zone.
        material: the constitutive law.
        body_force: optional dead body force (UFL vector expression, N/m^3).
        traction: optional dead traction on the ``loaded`` zone (UFL, Pa).
        dirichlet: displacement imposed on the fixed zone: None (clamped), or a
            callable ``x -> (3, n)`` array / `dolfinx.fem.Function` to interpolate
            (load stepping scales the loads, not this displacement).
        petsc_options: options for PETSc, without a prefix, passed through to
            the KSP of a linear material (`LINEAR_SOLVER`), or to SNES, its line
            search, KSP and PC (`NEWTON`, `DIRECT_NEWTON`; a leading ``-`` is
            dropped). ``"newton"`` refuses ``ksp_type preonly`` (it would apply the
            lagged factorisation as if it were the tangent, and the adjoint must be
            exact), Krylov methods without right preconditioning (cg, minres), and
            the options it sets itself (`MODEL_OWN_OPTIONS`: the GMRES limit and
            tolerances of its forcing term, the preconditioning side, the step test).
        quadrature_degree: of the internal energy; P1 strains are cell-wise
            constant, so 1 is exact for every material here.
        load_quadrature_degree: of the dead loads (UFL would otherwise estimate
            a huge degree for non-polynomial expressions).
        max_load_steps: how many load increments a failed Newton solve may be
            split into before `ConvergenceError` is raised.
        warm_load_steps: of ``"newton"``: the same for a solve that starts from an
            equilibrium under load (the current state or a remembered one, not rest).
            Default None: ``max_load_steps``. 1 rejects such a load at once
            (``Tracker(trial_load_steps=1)``, see `liverreg.tracking`): a trial point
            that Newton cannot reach from an equilibrium is beyond a limit point of
            the load path, or beyond where the optimiser's model of the state holds,
            and load steps cannot pass a limit point; shortening the step is then
            the optimiser's job, which knows the objective. A solve from rest keeps
            ``max_load_steps``.
        load_rtol: Newton also stops when the residual is below this fraction of
            the norm of the loads (sought and current): a warm start's first
            residual can be so small that ``snes_rtol`` alone would ask for less
            than round-off.
        nonlinear_solver: ``"newton"`` (default) or ``"snes-direct"``, see above.
        line_search: of ``"newton"``: ``"basic"`` (default: the full Newton step,
            with load stepping as the safeguard) or ``"energy"`` (SNES's ``bt`` on
            the energy); ``snes_linesearch_type`` overrides it. Why the full step:
            from a nearby equilibrium (warm starts, the evaluations of a
            registration) it is what converges quadratically, and it measured best
            from rest too (6 iterations on the phantom against 7 for bt on the
            energy); bt's test of the energy decrease becomes a coin flip on
            round-off near a solution, and on the published neo-Hookean s3 it
            failed (SNES reason -6) at 34 trial points in 4 frames, where the full
            step failed at none.
        refactor_iterations: of ``"newton"``: the tangent is refactorised before
            the next solve once the GMRES iterations beyond the first of each solve,
            summed since the last factorisation, reach this number. This is the
            rent-or-buy rule: a solve on a fresh factorisation needs one iteration,
            so the extra iterations are what the lagged one costs; renewing it once
            they have cost a factorisation never spends more than twice what the
            best choice made in hindsight would, whatever the sequence of states.
            (A refactorisation after any solve of more than 5 iterations would
            refactorise at nearly every evaluation: the adjoint, solved to 1e-10,
            needs 6 to 10 on a lagged factorisation.)
            Default None: the cost of an assembly and factorisation over that of a
            GMRES iteration, counted from MUMPS's analysis of the tangent (flops
            per factor entry, see `REFACTOR_ITERATIONS`; 20 on the 3829-node liver,
            and 20 for another factorisation package), so that the same inputs
            give the same answer run after run, whatever the machine's load.
            ``"timed"``: that ratio timed as the solver runs: it follows the
            machine, so a run's path and answer depend on the machine's load (two
            runs of the published neo-Hookean s4 converged at 40 and 50 of its 50
            steps).
        warm_starts: of ``"newton"``: how many recent equilibria (load and state)
            are remembered; each solve starts from the one whose load is nearest
            to the load sought (the current state included). An optimiser's
            trial points jump about: a line search backtracking from a far trial
            point returns near the last iterate, whose state is a far better
            start than the far point's. Default 8: more than the evaluations
            between two iterates of L-BFGS-B, for the memory of 8 states.
        secant_predictor: of ``"newton"``: start Newton, when it is better, from the
            secant predictor through the remembered equilibria instead of the nearest
            one (see `_secant_prediction`): an optimiser's trial points lie partly
            along its earlier steps, along which the predictor has the nonlinear
            response that the tangent lacks (on the published neo-Hookean s1,
            2.55 instead of 2.80 Newton iterations per evaluation). When Newton fails
            from it, the solve goes on from the nearest equilibrium with load stepping.
        adjoint_rtol: of ``"newton"``: relative residual of the adjoint solve.
            Default 1e-10: the gradient is then exact far below what L-BFGS-B or a
            Taylor test can see, for one or two GMRES iterations more than 1e-6.

    Attributes:
        solves: counts the calls that may have changed the state ``u`` (also
            the failed ones, and a `ReducedFunctional`'s exact write of a linear
            state), so that a cached state can be recognised.
        residual_history: residual norms of the last Newton solve (the last
            load step), the first one at the starting state.
        newton_iterations, factorisations, krylov_iterations, tangent_actions,
        newton_attempts:
            running totals (Newton iterations of every attempt, factorisations of
            the tangent, GMRES iterations, matrix-free tangent applications, Newton
            attempts: more than one per solve when it needed load steps).
        newton_reason: why the last Newton solve stopped (a short sentence).
    """

    def __init__(self, body: Body, material: Material, body_force=None, traction=None,
                 dirichlet: Callable | fem.Function | None = None,
                 petsc_options: dict | None = None, quadrature_degree: int = 1,
                 load_quadrature_degree: int = 4, max_load_steps: int = 64,
                 load_rtol: float = 1e-11, nonlinear_solver: str = "newton",
                 line_search: str = "basic", refactor_iterations: int | str | None = None,
                 adjoint_rtol: float = 1e-10, warm_starts: int = 8,
                 secant_predictor: bool = True, warm_load_steps: int | None = None):
        if "fixed" not in body.zones:
            raise ValueError("the body has no fixed zone: equilibrium would not be unique")
        if nonlinear_solver not in NONLINEAR_SOLVERS:
            raise ValueError(f"nonlinear_solver must be one of {NONLINEAR_SOLVERS}, "
                             f"got {nonlinear_solver!r}")
        if line_search not in LINE_SEARCHES:
            raise ValueError(f"line_search must be one of {LINE_SEARCHES}, got {line_search!r}")
        if not (refactor_iterations is None or refactor_iterations == "timed"
                or (not isinstance(refactor_iterations, str) and int(refactor_iterations) >= 1)):
            raise ValueError(f"refactor_iterations must be >= 1, None or 'timed', "
                             f"got {refactor_iterations!r}")
        if not 0 < adjoint_rtol < 1:
            raise ValueError(f"adjoint_rtol must be in (0, 1), got {adjoint_rtol}")
        self.body, self.material = body, material
        if isinstance(max_load_steps, bool) or int(max_load_steps) != max_load_steps or \
                max_load_steps < 1:
            raise ValueError(f"max_load_steps must be an integer >= 1, got {max_load_steps!r}")
        self.max_load_steps = int(max_load_steps)
        if warm_load_steps is not None and int(warm_load_steps) < 1:
            raise ValueError(f"warm_load_steps must be >= 1 or None, got {warm_load_steps}")
        self.warm_load_steps = None if warm_load_steps is None else int(warm_load_steps)
        self.load_rtol = load_rtol
        self.nonlinear_solver = nonlinear_solver
        self.line_search = line_search
        self.refactor_iterations = (refactor_iterations if refactor_iterations in (None, "timed")
                                    else int(refactor_iterations))
        self._counted_threshold = None  # of refactor_iterations=None, from the first factor
        self.adjoint_rtol = float(adjoint_rtol)
        if int(warm_starts) < 0:
            raise ValueError(f"warm_starts must be >= 0, got {warm_starts}")
        self.warm_starts = int(warm_starts)
        self.solves = 0
        if not hasattr(material, "psi"):
            raise TypeError(f"material must be a liverreg material (lr.LinearElastic, "
                            f"lr.NeoHookean, ...; lr.material(name, E, nu) by name), got "
                            f"{material!r}")
        V = body.V
        self.u = fem.Function(V, name="displacement")
        v, du = ufl.TestFunction(V), ufl.TrialFunction(V)
        dx = ufl.dx(domain=body.mesh, metadata={"quadrature_degree": quadrature_degree})
        Fdef = ufl.Identity(3) + ufl.grad(self.u)
        energy = material.psi(Fdef) * dx
        self._energy_ufl = energy
        self._residual_ufl = ufl.derivative(energy, self.u, v)
        self._tangent_ufl = ufl.derivative(self._residual_ufl, self.u, du)
        self._residual = _compat.form(self._residual_ufl)
        self._tangent = _compat.form(self._tangent_ufl)

        # Dirichlet condition on every local dof of the fixed nodes
        _, fixed = body.local_dofs(body.zones["fixed"].nodes)
        # sorted, as dolfinx requires (it counts the owned ones by a binary search: the
        # input order can undercount them, leaving owned fixed rows without their 1)
        fixed = np.unique(fixed)
        if dirichlet is None:
            zero = np.zeros(3, dtype=_compat.scalar_type)
            self.bc = fem.dirichletbc(zero, fixed.astype(np.int32), V)
        else:
            g = dirichlet if isinstance(dirichlet, fem.Function) else fem.Function(V)
            if not isinstance(dirichlet, fem.Function):
                g.interpolate(dirichlet)
            self.bc = fem.dirichletbc(g, fixed.astype(np.int32))
        self.bcs = [self.bc]
        no = body.n_owned * 3
        mask = np.zeros(len(self.u.x.array), dtype=bool)
        mask[(3 * fixed[:, None] + np.arange(3)).ravel()] = True
        #: owned dof entries free of a Dirichlet condition
        self.free = ~mask[:no]

        # dead loads, assembled once: they do not follow the deformation
        terms, md = [], {"quadrature_degree": load_quadrature_degree}
        if body_force is not None:
            terms.append(ufl.inner(body_force, v) * ufl.dx(domain=body.mesh, metadata=md))
        if traction is not None:
            if "loaded" not in body.zones:
                raise ValueError("a traction needs a loaded zone on the body")
            terms.append(ufl.inner(traction, v) * body.ds("loaded")(metadata=md))
        self.dead_load = np.zeros(no)
        if terms:
            vec = fem_petsc.assemble_vector(_compat.form(sum(terms[1:], terms[0])))
            _compat.ghost_update_reverse(vec)
            self.dead_load = vec.array.copy()
            vec.destroy()

        self._x = _compat.petsc_vec(self.u)
        self._rhs = self._x.duplicate()
        self._A = fem_petsc.assemble_matrix(self._tangent, bcs=self.bcs)
        self._A.assemble()
        self._A_at = self.u.x.array.copy()  # the state the tangent was assembled at
        self._pc_ready = False  # whether the KSP's PC holds a factorisation of _A
        self.prefix = f"liverreg_{next(_prefixes)}_"
        self.residual_history: list[float] = []
        self.newton_iterations = 0
        self.newton_attempts = 0
        self.factorisations = 0
        self.krylov_iterations = 0
        self.tangent_actions = 0
        self.newton_reason = ""
        if material.is_linear:
            self._init_linear(petsc_options or {})
        else:
            self._init_newton(petsc_options or {})
        self._state_load = np.zeros(no)  # the load the current state u balances
        self._equilibria: list[tuple[np.ndarray, np.ndarray]] = []  # (load, u), recent first
        self._solved = False
        #: whether a solve may start from the secant predictor (see `_secant_prediction`)
        self.secant_predictor = bool(secant_predictor)
        self.predictions = 0  # solves started from the secant predictor
        # what the model holds in PETSc goes with it: the solvers (their factorisations)
        # and matrices, which dropping the Python objects does not free (measured: 37 MB
        # kept per liver model), and the options they read at each factorisation. Only
        # on one rank: destroying a distributed object is collective, and the garbage
        # collector runs when it will on each rank (a 2-rank run then hangs)
        held = [o for o in (getattr(self, "snes", None), self.ksp, getattr(self, "_J", None),
                            self._A) if o is not None] if body.comm.size == 1 else []
        self._finalizer = weakref.finalize(self, _release, self.prefix, held)
        self._finalizer.atexit = False  # (PETSc may be finalised by then)
        self.closed = False
        self._callback_error: BaseException | None = None

    def close(self) -> None:
        """Destroy the model's PETSc solvers, matrices and vectors now (collective).

        In serial dropping the model does it; on several ranks only this does (a
        destroy is collective, while the garbage collector runs at its own times on
        each rank). A closed model solves nothing more. Also ``with ForwardModel(...)
        as model:``.
        """
        if self.closed:
            return
        self.closed = True
        kinds = (PETSc.SNES, PETSc.KSP, PETSc.Mat, PETSc.Vec)  # users before the used
        # (not the vectors that wrap a Function's array: dolfinx owns them, and the
        # Function, which solve() returned, still hands them out)
        wrappers = {id(getattr(self, name, None)) for name in ("_x", "_du_vec")}
        held = [o for o in vars(self).values()
                if isinstance(o, PETSc.Object) and id(o) not in wrappers]
        for kind in kinds:
            for o in held:
                if isinstance(o, kind):
                    o.destroy()
        self._finalizer()  # its options (and, in serial, what it held: destroyed already)

    def __enter__(self) -> ForwardModel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("this ForwardModel is closed (close() destroyed its solvers)")

    # -- set-up -------------------------------------------------------------------
    def _init_linear(self, options: dict) -> None:
        self._A.setOption(PETSc.Mat.Option.SPD, True)
        _set_options(self.prefix, {**LINEAR_SOLVER, **options})
        self.ksp = PETSc.KSP().create(self.body.comm)
        self.ksp.setOptionsPrefix(self.prefix)
        self.ksp.setOperators(self._A)
        self.ksp.setFromOptions()
        self.ksp.setUp()  # the factorisation, once
        self.factorisations = 1
        # Dirichlet values lifted into a load-independent right-hand side
        self._lift = self._x.duplicate()
        self._lift.set(0.0)
        fem_petsc.apply_lifting(self._lift, [self._tangent], [self.bcs])
        _compat.ghost_update_reverse(self._lift)
        fem_petsc.set_bc(self._lift, self.bcs)

    def _init_newton(self, options: dict) -> None:
        # Round-off floor of the residual: about eps times the internal force of a
        # unit strain on an element, stiffness diagonal (N/m) times a cell size (m).
        body = self.body
        one = fem.Constant(body.mesh, _compat.scalar_type(1.0))
        volume = body.comm.allreduce(fem.assemble_scalar(
            _compat.form(one * ufl.dx(domain=body.mesh))), op=MPI.SUM)
        cells = body.mesh.topology.index_map(body.mesh.topology.dim).size_global
        diag = self._A.getDiagonal()
        self.residual_floor = 1e3 * np.finfo(float).eps * diag.norm() * (volume / cells) ** (1 / 3)
        diag.destroy()
        self._F = self._x.duplicate()
        self._load = self._x.duplicate()
        self._lagged = self.nonlinear_solver == "newton"
        if self._lagged:
            opts = {**NEWTON, "snes_linesearch_type": LINE_SEARCHES[self.line_search],
                    **options}
            opts = {k.lstrip("-"): v for k, v in opts.items()}
            if opts.get("ksp_type") == "preonly":
                raise ValueError("ksp_type preonly would apply the lagged factorisation as if "
                                 "it were the tangent: use a Krylov method, or "
                                 "nonlinear_solver='snes-direct'")
            own = sorted(k for k in options if k.lstrip("-") in MODEL_OWN_OPTIONS)
            if own:
                raise ValueError(f"{', '.join(own)}: set by the model itself with "
                                 "nonlinear_solver='newton' (GMRES_MAX_IT and the Newton "
                                 "forcing term; right preconditioning; its own residual "
                                 "test); use nonlinear_solver='snes-direct' to set them")
            if not _right_preconditioned(opts["ksp_type"]):
                raise ValueError(f"ksp_type {opts['ksp_type']} takes no right "
                                 "preconditioning, which nonlinear_solver='newton' uses (on "
                                 "the true residual): use gmres (the default), fgmres or bcgs")
        else:
            opts = {**DIRECT_NEWTON, **options}
        _set_options(self.prefix, opts)
        self.snes = PETSc.SNES().create(body.comm)
        self.snes.setOptionsPrefix(self.prefix)
        self.snes.setFunction(_weakly(self._eval_residual), self._F)
        self.ksp = self.snes.getKSP()
        self._warm = False  # whether the last attempt started near equilibrium
        if not self._lagged:
            self.snes.setJacobian(_weakly(self._eval_tangent), self._A)
            self.snes.setFromOptions()
            self._rtol, self._atol_option = self.snes.getTolerances()[:2]
            return
        self._du = fem.Function(body.V)
        self._du_vec = _compat.petsc_vec(self._du)
        self._action = _compat.form(ufl.action(self._tangent_ufl, self._du))
        self._energy = _compat.form(self._energy_ufl)
        self._Kd = self._x.duplicate()
        no = 3 * body.n_owned
        N = self._x.getSize()
        self._J = PETSc.Mat().createPython(((no, N), (no, N)), _TangentAction(self),
                                           comm=body.comm)
        self._J.setUp()
        # the energy line search: PETSc's bt fits the objective, when one is set,
        # with the residual (the energy's gradient) as its slope
        self.snes.setObjective(_weakly(self._eval_energy))
        self.snes.setJacobian(_weakly(self._eval_lagged_tangent), self._J, self._A)
        self.snes.setUpdate(_weakly(self._forcing_term))
        self.snes.setFromOptions()
        self._rtol, self._atol_option = self.snes.getTolerances()[:2]
        self._fnorm0 = 0.0  # the attempt's first residual
        self.snes.setConvergenceTest(_weakly(self._converged))
        # SNES and KSP have read their options: free their slots (PETSc 3.18's
        # options table is bounded); PC and MUMPS read theirs at factorisation
        # (not what they read at each solve: views, converged reasons)
        for k in opts:
            if k.startswith(("snes_", "ksp_")) and not ("view" in k or "reason" in k):
                PETSc.Options().delValue(self.prefix + k)
        self._x_ref, self._F_ref, self._Fw = (self._x.duplicate() for _ in range(3))
        self._e_ref = 0.0
        # the full step never asks for the energy: no reference to compute for it
        self._objective_used = opts.get("snes_linesearch_type") != "basic"
        # right preconditioning: GMRES minimises the true residual, which the
        # Newton forcing term and the adjoint tolerance are about
        self.ksp.setPCSide(PETSc.PC.Side.RIGHT)
        self.ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        # GMRES stopped at its limit on a lagged factorisation (the direction it
        # has is kept) has the next step on a fresh one
        fixed = self.refactor_iterations if isinstance(self.refactor_iterations, int) else 0
        self.ksp.setTolerances(max_it=max(GMRES_MAX_IT, 4 * fixed))
        self.snes.setMaxLinearSolveFailures(1 << 30)
        self._factored = False  # whether the PC holds a factorisation of _A
        self._refactor = False  # a solve was slow or failed: refactorise for the next one
        # the rent-or-buy rule: GMRES iterations beyond one per solve since the last
        # factorisation, and the measured costs (s) of a factorisation (assembly
        # included) and of a GMRES iteration (a running mean)
        self._excess = 0
        self._cost_factor = 0.0
        self._cost_iteration = 0.0
        self._tick = 0.0
        self.ksp.setMonitor(_weakly(self._monitor))
        self._eta_ref = self._eta_scale = self._eta_tol = 0.0  # forcing term, set per solve

    # -- callbacks for SNES -------------------------------------------------------
    def _eval_residual(self, snes, x, F) -> None:
        x.copy(self._x)
        _compat.ghost_update_forward(self._x)
        self._assemble_residual(F)

    def _assemble_residual(self, F) -> None:
        """F = internal force - load at the state ``self.u`` (ghosts up to date)."""
        with F.localForm() as f:
            f.set(0.0)
        fem_petsc.assemble_vector(F, self._residual)
        # self._x, not x: lifting reads ghost entries, which SNES's copy lacks. The
        # scale is positional: its keyword is `scale` in dolfinx 0.5, `alpha` in 0.9.
        fem_petsc.apply_lifting(F, [self._tangent], [self.bcs], [self._x], -1.0)
        _compat.ghost_update_reverse(F)
        F.axpy(-1.0, self._load)
        fem_petsc.set_bc(F, self.bcs, self._x, -1.0)

    def _eval_tangent(self, snes, x, A, P) -> None:
        x.copy(self._x)
        _compat.ghost_update_forward(self._x)
        self._factorised_tangent()

    def _factorised_tangent(self) -> None:
        """The KSP's PC made to hold a factorisation of the tangent at u (the direct
        solves of ``"snes-direct"``): assembled only if u moved since the last one (a
        warm start's first tangent is often the adjoint's last: the matrix untouched
        keeps its factorisation too), factorised only if not yet, where a failure is
        caught and retried."""
        if self._state_changed():
            self._assemble_tangent()
            self.factorisations += 1
        if not self._pc_ready:
            self._factorise(self._A)

    def _state_changed(self) -> bool:
        """Whether u moved since the tangent was assembled, on any rank (collective)."""
        moved = not np.array_equal(self._A_at, self.u.x.array)
        return self.body.comm.allreduce(moved, op=MPI.LOR)

    def _assemble_tangent(self) -> None:
        self._pc_ready = False
        self._A.zeroEntries()
        fem_petsc.assemble_matrix(self._A, self._tangent, bcs=self.bcs)
        self._A.assemble()
        self._A_at = self.u.x.array.copy()

    # -- solves -------------------------------------------------------------------
    def solve(self, load: np.ndarray | None = None) -> fem.Function:
        """Solve F(u) = dead loads + ``load``.

        Args:
            load: owned nodal forces, (3 n_owned,) in this rank's dof order, as
                `Control.load` gives, or None for the dead loads alone; for
                forces in input node order use `solve_forces`.

        Returns:
            The displacement (``self.u``, updated in place and warm-started).

        Raises:
            ConvergenceError: when Newton fails even with load stepping; the
                state is then the last converged one.
            ValueError: on a load of the wrong shape or with non-finite values.
        """
        self._check_open()
        total = self.dead_load if load is None else self.dead_load + self._check_owned(load)
        self.solves += 1
        # a failure other than Newton's own (which restores the last converged state
        # itself): a factorisation that fails twice, an interrupt, leaves u anywhere;
        # put back the equilibrium it had, so that the adjoint and warm starts stay true
        saved, saved_load = self.u.x.array.copy(), self._state_load.copy()
        try:
            if self.material.is_linear:
                self._rhs.array[:] = self._lift.array + np.where(self.free, total, 0.0)
                self._linear_solve(self._rhs, self._x)
                _compat.ghost_update_forward(self._x)
            else:
                self._solve_nonlinear(total)
        except ConvergenceError:
            raise  # (the state is the last converged one, with its load)
        except BaseException:
            # (the nearest remembered equilibrium may have moved both before Newton)
            self.u.x.array[:] = saved
            self._state_load = saved_load
            raise
        self._state_load = total.copy()
        self._solved = True
        return self.u

    def _linear_solve(self, b, x, transpose: bool = False) -> None:
        """One solve with the current factorisation; a failed one is retried once
        on a fresh factorisation (with MUMPS, four times its workspace relaxation
        ICNTL(14) after a workspace error: its estimate depends on the parallel
        ordering and can fall short), then raises rather than leave inf in x."""
        for attempt in range(2):
            (self.ksp.solveTranspose if transpose else self.ksp.solve)(b, x)
            reason = self.ksp.getConvergedReason()
            if reason >= 0:
                self._pc_ready = True
                return
            info, relax, _ = self._factor_failure()
            if attempt == 0:
                self.ksp.reset()  # drop the factorisation; set it up anew
                self.ksp.setOperators(self._A)
                self._relax_workspace(relax, info)
                self.ksp.setFromOptions()
        raise LinearSolveError(f"the direct solve failed twice (KSP reason {reason}{info}); "
                               "try other PETSc options, e.g. mat_mumps_icntl_14: 200")

    def _factor_failure(self) -> tuple[str, int | None, int]:
        """MUMPS's error code as text, the workspace relaxation ICNTL(14) to retry with
        when the error is a workspace one (None otherwise, or not MUMPS), and the code
        (0 when not MUMPS)."""
        try:
            F = self.ksp.getPC().getFactorMatrix()
            code = int(F.getMumpsInfog(1))
        except Exception:  # noqa: BLE001 - not MUMPS, or no factor yet
            return "", None, 0
        relax = 4 * max(int(F.getMumpsIcntl(14)), 20) if code in MUMPS_WORKSPACE_ERRORS else None
        return f", MUMPS INFOG(1) = {code}", relax, code

    def _relax_workspace(self, relax: int | None, info: str) -> None:
        if relax is not None:
            prefix = self.ksp.getOptionsPrefix() or ""
            PETSc.Options()[f"{prefix}mat_mumps_icntl_14"] = relax
            log.info("MUMPS workspace error%s: refactorising with ICNTL(14) = %d", info, relax)

    # -- SNES with a lagged factorisation -------------------------------------------
    def _energy_at(self, x) -> float:
        """Potential energy at x: internal energy minus the load's work (u = x after)."""
        x.copy(self._x)
        _compat.ghost_update_forward(self._x)
        e = self.body.comm.allreduce(fem.assemble_scalar(self._energy), op=MPI.SUM)
        return float(e - self._load.dot(self._x))

    def _eval_energy(self, snes, x) -> float:
        """SNES objective: the potential energy, for bt's sufficient decrease test.

        Near convergence a Newton step lowers the energy by far less than the
        round-off of the energy (the decrease scales with the residual squared),
        and bt would cut good steps on noise. When the energy differs from the
        current iterate's by less than 1e3 eps times its terms, the difference
        is taken instead from the residuals (the energy's gradient) by the
        trapezoidal rule along the step, exact for a quadratic energy, which the
        energy is to far below round-off so near its minimum.
        """
        e = self._energy_at(x)
        if not np.isfinite(e):
            # an inverted element: bt stops on a non-finite objective, while a
            # huge one makes its fit shrink the step to a tenth
            return 1e300
        roundoff = 1e3 * np.finfo(float).eps * (abs(e) + abs(self._load.dot(self._x)))
        if abs(e - self._e_ref) > roundoff:
            return e
        d, F = self._Fw.duplicate(), self._Fw
        self._assemble_residual(F)
        F.axpy(1.0, self._F_ref)
        x.copy(d)
        d.axpy(-1.0, self._x_ref)
        de = 0.5 * F.dot(d)
        d.destroy()
        return self._e_ref + de

    def _eval_lagged_tangent(self, snes, x, J, P) -> None:
        """SNES Jacobian: the shell J reads u = x; P (the factorised tangent) is
        reassembled only when the last GMRES solve was slow or failed."""
        x.copy(self._x)
        _compat.ghost_update_forward(self._x)
        self._prepare_preconditioner()

    def _monitor(self, ksp, its: int, rnorm: float) -> None:
        """KSP monitor: counts the iterations beyond a solve's first and times them."""
        now = time.perf_counter()
        if its >= 1:
            dt = now - self._tick
            self._cost_iteration = (dt if self._cost_iteration == 0.0
                                    else 0.9 * self._cost_iteration + 0.1 * dt)
        if its >= 2:
            self._excess += 1
        self._tick = now

    def refactor_threshold(self) -> float:
        """Extra GMRES iterations that trigger a refactorisation (collective)."""
        if isinstance(self.refactor_iterations, int):
            return float(self.refactor_iterations)
        if self.refactor_iterations is None:
            if self._counted_threshold is None and self._factored:
                self._counted_threshold = self._count_threshold()
            return self._counted_threshold or REFACTOR_ITERATIONS
        comm = self.body.comm  # every rank must decide alike: the slowest rank's costs
        factor = comm.allreduce(self._cost_factor, op=MPI.MAX)
        iteration = comm.allreduce(self._cost_iteration, op=MPI.MAX)
        if iteration <= 0.0:  # nothing timed yet
            return float(GMRES_MAX_IT)
        return max(1.0, factor / iteration)

    def _count_threshold(self) -> float:
        """`REFACTOR_ITERATIONS` scaled by the cube root of the factor's flops per
        entry, from MUMPS's analysis (global, so alike on every rank; fixed by the
        tangent's pattern); `REFACTOR_ITERATIONS` for another package or before any
        factorisation."""
        try:
            F = self.ksp.getPC().getFactorMatrix()
            flops, entries = float(F.getMumpsRinfog(1)), int(F.getMumpsInfog(20))
        except Exception:  # noqa: BLE001 - not MUMPS, or no factor yet
            return REFACTOR_ITERATIONS
        if entries < 0:  # INFOG(20) < 0: the count in millions
            entries = -entries * 10**6
        if not (flops > 0 and entries > 0):
            return REFACTOR_ITERATIONS
        return max(1.0, REFACTOR_ITERATIONS * (flops / entries / REFACTOR_DENSITY) ** (1 / 3))

    def _prepare_preconditioner(self) -> None:
        if self._factored and (self._excess >= self.refactor_threshold()
                               or self.ksp.getConvergedReason() < 0):
            self._refactor = True  # the rent-or-buy rule, or a failed solve
        fresh = not self._factored or self._refactor
        pc = self.ksp.getPC()
        pc.setReusePreconditioner(not fresh)
        if fresh:
            t = time.perf_counter()
            self._assemble_tangent()
            # factorise now, to time it; KSPSolve then finds the PC up to date
            self._factorise(self._J, self._A)
            self._cost_factor = time.perf_counter() - t
            self.factorisations += 1
            self._factored, self._refactor, self._excess = True, False, 0

    def _factorise(self, *operators) -> None:
        """Set the KSP's operators and factorise now (KSPSolve then finds the PC up to
        date). A failed factorisation would give inf steps (SNES reason -4 at every
        load step): after a MUMPS workspace error it is redone at once with four
        times ICNTL(14), as in `_linear_solve`."""
        pc = self.ksp.getPC()
        for attempt in range(2):
            self.ksp.setOperators(*operators)
            pc.setUp()
            info, relax, code = self._factor_failure()
            # (a factor MUMPS reports failed, e.g. singular, is no factorisation to
            # read stability from)
            self._pc_ready = relax is None and code >= 0
            if relax is None:
                return
            if attempt == 0:
                pc.reset()
                self._relax_workspace(relax, info)
                pc.setFromOptions()
        raise LinearSolveError(f"the factorisation of the tangent failed twice ({info[2:]});"
                               " try other PETSc options, e.g. mat_mumps_icntl_14: 200")

    def _converged(self, snes, its: int, norms) -> int:
        """SNES convergence test: PETSc's default (absolute and relative residual
        tolerances, a NaN residual), and a warm attempt abandoned when its residual
        exceeds the starting one (see `WARM_START_RESIDUAL`)."""
        fnorm = norms[2]
        reason = PETSc.SNES.ConvergedReason
        if its == 0:
            self._fnorm0 = fnorm
            self._warm = fnorm <= WARM_START_RESIDUAL * self._eta_scale
        if not np.isfinite(fnorm):
            return reason.DIVERGED_FNORM_NAN
        if fnorm < self._atol:
            return reason.CONVERGED_FNORM_ABS
        if its > 0 and fnorm <= self._rtol * self._fnorm0:
            return reason.CONVERGED_FNORM_RELATIVE
        if its > 1 and self._warm and fnorm > self._fnorm0:
            return reason.DIVERGED_DTOL
        return reason.CONVERGED_ITERATING

    def _forcing_term(self, snes, its: int) -> None:
        """SNES update, before each Newton step: the GMRES tolerance of the step.

        Inexact Newton: a relative residual eta = ||F|| / ||load|| keeps the
        quadratic convergence, and at most 1e-3: with a lagged factorisation
        GMRES gains about a decade per iteration, so a tighter solve costs an
        iteration or two while a looser one costs Newton iterations (from zero
        on the phantom: 9 at 0.1, 7 at 1e-3). No finer than the final
        tolerance needs.
        """
        fnorm = snes.getFunctionNorm()
        if its == 0:
            self._eta_tol = max(self._atol, self._rtol * fnorm)
            if self._eta_scale == 0:  # no load either way: relative to the first residual
                self._eta_ref = fnorm if fnorm > 0 else 1.0
        eta = min(1e-3, max(fnorm / self._eta_ref, 0.1 * self._eta_tol / max(fnorm, 1e-300)))
        self.ksp.setTolerances(rtol=eta, atol=0.0)
        if self._objective_used:
            # the reference of the objective's round-off-free energy differences
            x = snes.getSolution()
            x.copy(self._x_ref)
            self._F.copy(self._F_ref)
            self._e_ref = self._energy_at(x)

    def _newton(self, load: np.ndarray) -> bool:
        self._load.array[:] = load
        # the internal forces are about the load balanced now or the one sought
        sq = np.array([load @ load, self._state_load @ self._state_load])
        scale = np.sqrt(self.body.comm.allreduce(sq, op=MPI.SUM).max())
        self._atol = max(self._atol_option, self.load_rtol * scale, self.residual_floor)
        self._eta_scale = self._eta_ref = scale
        self.snes.setTolerances(atol=self._atol)
        x = self._x.copy()
        # every iterate satisfies the Dirichlet condition: the Newton steps are
        # then zero on the fixed dofs and the energy is that of admissible states
        fem_petsc.set_bc(x, self.bcs)
        self.snes.setConvergenceHistory(reset=True)
        self.newton_attempts += 1
        with _raising(self):
            self.snes.solve(None, x)
        reason = self.snes.getConvergedReason()
        self.newton_iterations += self.snes.getIterationNumber()
        self.krylov_iterations += self.snes.getLinearSolveIterations()
        ok = reason > 0
        res, _ = self.snes.getConvergenceHistory()
        self.residual_history = [float(r) for r in res]
        self.newton_reason = f"{'converged' if ok else 'diverged'}: SNES reason {reason}"
        if ok:
            x.copy(self._x)
            _compat.ghost_update_forward(self._x)
        x.destroy()
        return ok


    def _adjoint_lagged(self, b, p) -> None:
        """K p = b (the tangent of an energy is symmetric) by GMRES on the shell
        tangent at u with the lagged factorisation, refactorised when slow."""
        for _ in range(2):
            self._prepare_preconditioner()
            self.ksp.setOperators(self._J, self._A)
            self.ksp.setTolerances(rtol=self.adjoint_rtol, atol=0.0)
            p.set(0.0)
            with _raising(self):
                self.ksp.solve(b, p)
            self.krylov_iterations += self.ksp.getIterationNumber()
            if self.ksp.getConvergedReason() > 0:
                return
            self._refactor = True
        raise LinearSolveError("the adjoint solve failed even on a fresh factorisation "
                               f"(KSP reason {self.ksp.getConvergedReason()})")

    def start_from(self, u: np.ndarray, load: np.ndarray | None) -> None:
        """Make a known equilibrium the current state, for the next solve to start from.

        Args:
            u: the displacement's local array (``u.x.array``, ghosts included) of an
                equilibrium solved earlier.
            load: the load it balances, as given to `solve` (None: the dead loads).
        """
        u = np.asarray(u, dtype=float)
        ok = u.shape == self.u.x.array.shape and bool(np.all(np.isfinite(u)))
        if not self.body.comm.allreduce(ok, op=MPI.LAND):  # (every rank, or none)
            raise ValueError(f"u must be {self.u.x.array.shape} finite values (on every rank)")
        total = self.dead_load if load is None else self.dead_load + self._check_owned(load)
        self.u.x.array[:] = u
        self._state_load = total.copy()
        self._solved = True
        self.solves += 1  # the state changed: a cached one is not this

    @contextlib.contextmanager
    def from_rest(self):
        """Solves in this block start from the reference state (u = 0), with load
        stepping as from a cold start: the remembered equilibria are not used as
        starting points there (nor forgotten; what the block solves is remembered)."""
        kept = self._equilibria
        self._equilibria = []
        try:
            # u = 0 balances no load at all (dead loads included): load stepping from
            # there applies every load
            self.u.x.array[:] = 0.0
            self._state_load = np.zeros_like(self._state_load)
            self._solved = True
            self.solves += 1
            yield self
        finally:
            self._equilibria = (self._equilibria + kept)[: self.warm_starts]

    def solve_forces(self, forces: np.ndarray) -> fem.Function:
        """Solve under nodal forces (n_input, 3) given in the node order of the input file."""
        forces = np.asarray(forces, dtype=float)
        if forces.shape != (self.body.n_input, 3):
            raise ValueError(f"nodal forces must be ({self.body.n_input}, 3) in input node "
                             f"order, got {forces.shape}")
        return self.solve(self.body.from_input_order(forces)[: self.body.n_owned].ravel())

    def _check_owned(self, v) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        n = 3 * self.body.n_owned
        # every rank refuses it, or none: one rank's refusal would leave the others in
        # the next collective solve (0: a wrong shape somewhere, 1: non-finite, 2: good)
        here = 0 if v.shape != (n,) else 2 if np.all(np.isfinite(v)) else 1
        status = self.body.comm.allreduce(here, op=MPI.MIN)
        if status == 0:
            hint = " (input-order forces go to solve_forces)" if v.ndim == 2 else ""
            raise ValueError(f"expected {n} owned dof values on this rank, got shape "
                             f"{v.shape}{hint} (on this rank or another)")
        if status == 1:
            raise ValueError("non-finite values in a load or adjoint right-hand side")
        return v

    def _nearest_equilibrium(self, target: np.ndarray) -> None:
        """Move u to the remembered equilibrium whose load is nearest to ``target``."""
        if not self._equilibria:
            return
        d = [target - self._state_load] + [target - load for load, _ in self._equilibria]
        dist = self.body.comm.allreduce(np.array([v @ v for v in d]), op=MPI.SUM)
        k = int(np.argmin(dist))  # ties go to the current state, then the most recent
        if k > 0 and dist[k] < dist[0]:
            load, u = self._equilibria[k - 1]
            self.u.x.array[:] = u
            self._state_load = load.copy()

    def _secant_prediction(self, target: np.ndarray) -> bool:
        """Move u from the nearest equilibrium to the secant predictor, if better.

        The load sought is fitted (least squares) by the nearest equilibrium's load
        plus a combination of the other remembered loads' differences from it; the
        same combination of their states' differences is added to the state. It is
        exact along the remembered directions to first order and takes in their
        nonlinear response, which the tangent (Newton's first step) lacks. Kept
        only when its residual is below the nearest equilibrium's (one residual
        assembly, a fraction of a Newton iteration); u is unchanged otherwise.
        """
        if not self.secant_predictor or len(self._equilibria) < 2:
            return False
        comm = self.body.comm
        base_load, base_u = self._state_load, self.u.x.array.copy()
        pairs = [(load - base_load, u - base_u) for load, u in self._equilibria]
        D = np.array([dl for dl, _ in pairs]).T  # (3 n_owned, m)
        r = target - base_load
        G = comm.allreduce(D.T @ D, op=MPI.SUM)
        h = comm.allreduce(D.T @ r, op=MPI.SUM)
        # the nearest equilibria first; one whose load difference is (nearly) in the
        # span of those kept adds nothing but a blend of states along one direction
        keep: list[int] = []
        for j in np.argsort(np.diag(G)):
            if G[j, j] <= 0:
                continue
            if keep:
                S = np.ix_(keep, keep)
                proj = G[j, keep] @ np.linalg.solve(G[S], G[keep, j])
                if G[j, j] - proj <= 1e-8 * G[j, j]:
                    continue
            keep.append(int(j))
        if not keep:
            return False
        beta = np.zeros(len(pairs))
        beta[keep] = np.linalg.solve(G[np.ix_(keep, keep)], h[keep])
        step = sum(b * du for b, (_, du) in zip(beta, pairs, strict=True) if b)
        self.u.x.array[:] = base_u + step
        self._load.array[:] = target
        self._assemble_residual(self._F)
        res = self._F.norm()
        rf = np.where(self.free, r, 0.0)
        if np.isfinite(res) and res < np.sqrt(comm.allreduce(rf @ rf, op=MPI.SUM)):
            self.predictions += 1
            return True
        self.u.x.array[:] = base_u
        return False

    def _remember(self, target: np.ndarray) -> None:
        if self.warm_starts > 0:
            # most recent first; argmin then prefers it on a tie
            self._equilibria.insert(0, (target.copy(), self.u.x.array.copy()))
            del self._equilibria[self.warm_starts:]

    def _solve_nonlinear(self, target: np.ndarray) -> None:
        if self.nonlinear_solver == "newton":
            self._nearest_equilibrium(target)
            base = self.u.x.array.copy()
            if self._secant_prediction(target):
                if self._newton(target):
                    self._remember(target)
                    return
                self.u.x.array[:] = base  # load stepping from the equilibrium instead
        start, done, step = self._state_load.copy(), 0.0, 1.0
        last = self.u.x.array.copy()
        steps = self.max_load_steps
        while done < 1.0:
            theta = min(1.0, done + step)
            if self._newton(start + theta * (target - start)):
                done, step = theta, 1.5 * step  # grow gently after a success
                last[:] = self.u.x.array
                if done >= 1.0:
                    self._remember(target)
                continue
            # the whole load failed from an equilibrium under load (not from rest):
            # `warm_load_steps` applies (asked only then: a collective, made alike on
            # every rank, since Newton fails on all of them at once)
            if (done == 0.0 and theta == 1.0 and self.warm_load_steps
                    and self.body.comm.allreduce(float(start @ start), op=MPI.SUM) > 0):
                steps = self.warm_load_steps
            self.u.x.array[:] = last
            step /= 2
            if step < 1.0 / steps:
                self._state_load = start + done * (target - start)
                how = f"even with load steps of 1/{steps}" if steps > 1 else "in one step"
                if steps != self.max_load_steps:
                    how = f"from an equilibrium under load {how} (warm_load_steps)"
                raise ConvergenceError(
                    f"Newton did not converge ({self.newton_reason}) {how}; the state is "
                    f"left at the last converged one ({done:.3g} of the load). Try a smaller load, "
                    "a stiffer material or other PETSc options.")

    def adjoint(self, rhs: np.ndarray) -> np.ndarray:
        """Solve the adjoint system grad F(u)^T p = rhs at the current state.

        Args:
            rhs: owned entries of dJ/du (3 n_owned,); Dirichlet rows are ignored.

        Returns:
            p, owned entries (3 n_owned,), zero on the fixed dofs.
        """
        self._check_open()
        if not self._solved:
            raise RuntimeError("solve() must run before adjoint()")
        rhs = self._check_owned(rhs)
        self._rhs.array[:] = np.where(self.free, rhs, 0.0)
        p = self._rhs.duplicate()
        if self.material.is_linear or not self._lagged:
            if not self.material.is_linear:
                # the last Newton tangent was taken one iterate before the solution
                self._factorised_tangent()
            self._linear_solve(self._rhs, p, transpose=True)
        else:
            try:
                self._adjoint_lagged(self._rhs, p)
            except LinearSolveError:
                p.destroy()
                raise
        out = p.array.copy()
        p.destroy()
        return out

    def stiffness(self) -> PETSc.Mat:
        """The stiffness matrix K: the tangent at the reference state (u = 0), with the
        fixed rows, as a new assembled matrix (the model's own form and quadrature;
        the model's state is left as it was)."""
        self._check_open()
        state = self.u.x.array.copy()
        self.u.x.array[:] = 0.0
        try:
            K = fem_petsc.assemble_matrix(self._tangent, bcs=self.bcs)
            K.assemble()
        finally:
            self.u.x.array[:] = state
        return K

    def sensitivity(self, loads: np.ndarray) -> np.ndarray:
        """Response K^{-1} B of a linear model to several loads at once.

        Args:
            loads: owned nodal loads, (3 n_owned, k), without dead loads.

        Returns:
            Owned displacement entries (3 n_owned, k), zero on the fixed dofs.
        """
        self._check_open()
        if not self.material.is_linear:
            raise ValueError("the sensitivity matrix is exact only for a linear material")
        loads = np.asarray(loads, dtype=float)
        if loads.ndim != 2 or loads.shape[0] != 3 * self.body.n_owned:
            raise ValueError(f"loads must have {3 * self.body.n_owned} rows (owned dofs) and "
                             f"one column a load, got shape {loads.shape}")
        if not self.body.comm.allreduce(bool(np.all(np.isfinite(loads))), op=MPI.LAND):
            raise ValueError("loads must be finite (on every rank)")
        loads = np.where(self.free[:, None], loads, 0.0)
        out = np.empty_like(loads)
        b, x = self._rhs.duplicate(), self._rhs.duplicate()
        try:
            k = 0
            while k < loads.shape[1]:
                # the rest at once, once a single solve has factorised (and retried):
                # a multi-right-hand-side solve of the factor, about a fifth of the cost
                # of as many single ones (the dense responses of `ReducedFunctional` and
                # `SparseRegistration`: thousands of columns); one by one if it fails
                if k > 0 and self._factor_solves_blocks() and self._block_solve(
                        loads[:, k:], out[:, k:]):
                    break
                b.array[:] = loads[:, k]
                self._linear_solve(b, x)
                out[:, k] = x.array
                k += 1
        finally:
            b.destroy()
            x.destroy()
        return out

    def _factor_solves_blocks(self) -> bool:
        """Whether the linear solver is a direct factorisation (KSP preonly, PC lu or
        cholesky) of the matrix itself (no ``ksp_diagonal_scale``: its factor is of a
        scaled one) whose factor can solve several right-hand sides at once."""
        if PETSc.Options().hasName(f"{self.prefix}ksp_diagonal_scale"):
            return False
        try:
            pc = self.ksp.getPC()
            return (self.ksp.getType() == "preonly" and pc.getType() in ("lu", "cholesky")
                    and self._pc_ready)
        except PETSc.Error:
            return False

    def _block_solve(self, loads: np.ndarray, out: np.ndarray,
                     entries: int = BLOCK_ENTRIES) -> bool:
        """out = K^{-1} loads with the current factor, a block of columns per
        MatMatSolve (at most ``entries`` values per block: 64 MB); False (collective)
        when the factor's package fails at it (the caller then solves one by one)."""
        no, N, comm = loads.shape[0], self._x.getSize(), self.body.comm
        width = max(1, entries // max(N, 1))
        F = self.ksp.getPC().getFactorMatrix()
        for k in range(0, loads.shape[1], width):
            cols = slice(k, min(k + width, loads.shape[1]))
            n = cols.stop - cols.start
            B = PETSc.Mat().createDense(((no, N), (None, n)),
                                        array=np.asfortranarray(loads[:, cols]), comm=comm)
            B.assemble()
            X = PETSc.Mat().createDense(((no, N), (None, n)), comm=comm)
            X.setUp()
            X.assemble()
            try:
                F.matSolve(B, X)  # (a MUMPS error is every rank's: INFOG)
                out[:, cols] = X.getDenseArray()
            except PETSc.Error:
                return False
            finally:
                B.destroy()
                X.destroy()
        if not comm.allreduce(bool(np.all(np.isfinite(out))), op=MPI.LAND):
            raise LinearSolveError("the response is not finite (a singular stiffness or tangent?)")
        return True

    def tangent_stable(self) -> bool | None:
        """Whether the last factorised tangent is positive definite: at an equilibrium
        (after `tangent_response`), whether it is a stable one.

        From MUMPS's count of negative pivots (INFOG(12)) in its symmetric
        factorisation; None when the factorisation does not tell (an LU, or not
        MUMPS). A linear model is always stable.
        """
        self._check_open()
        if self.material.is_linear:
            return True
        pc = self.ksp.getPC()
        if pc.getType() != "cholesky" or not self._pc_ready:
            return None
        try:
            return pc.getFactorMatrix().getMumpsInfog(12) == 0
        except Exception:  # noqa: BLE001 - not MUMPS
            return None

    def tangent_response(self, loads: np.ndarray) -> np.ndarray:
        """First-order response K(u)^{-1} L of the state at the current equilibrium u
        to several load changes L at once (`sensitivity` for a linear model).

        A nonlinear model factorises its tangent at u unless the factorisation it
        holds is already of that tangent, and keeps it as Newton's lagged one; the
        columns are then solved together (one multi-right-hand-side solve, about a
        fifth of the cost of as many single ones).

        Args:
            loads: owned nodal loads, (3 n_owned, k).

        Returns:
            Owned displacement entries (3 n_owned, k), zero on the fixed dofs.
        """
        self._check_open()
        no = 3 * self.body.n_owned
        if not sp.issparse(loads):
            loads = np.asarray(loads, dtype=float)
        if loads.ndim != 2 or loads.shape[0] != no:
            raise ValueError(f"loads must have {no} rows (owned dofs), got shape {loads.shape}")
        if self.material.is_linear:
            return self.sensitivity(loads.toarray() if sp.issparse(loads) else loads)
        if not self._solved:
            raise RuntimeError("solve() must run before tangent_response()")
        # (sparse loads stay sparse: a tool's nodal loads are one entry per column)
        loads = (sp.diags(self.free.astype(float)) @ loads).tocoo() if sp.issparse(loads) \
            else sp.coo_matrix(np.where(self.free[:, None], loads, 0.0))
        if self._lagged:
            # the lagged factorisation is of an earlier state unless u is where the
            # tangent was last assembled and factorised
            if self._state_changed() or not self._pc_ready:
                self._refactor = True
            self._prepare_preconditioner()
        else:
            self._factorised_tangent()
        k = loads.shape[1]
        if k == 0:
            return np.zeros((no, 0))
        if self.body.comm.size > 1:
            # (PETSc 3.18's distributed sparse right-hand sides fail: MUMPS -27)
            out = np.empty((no, k))
            if not self._block_solve(loads.toarray(), out):
                raise LinearSolveError("the factor of the tangent failed at a "
                                       "multi-right-hand-side solve")
            return np.where(self.free[:, None], out, 0.0)
        # the loads as a sparse transposed matrix: MUMPS then skips the elimination
        # of the zero blocks of each column (ICNTL(20)), 0.2 s against 0.3 s dense
        # for the 141 nodal loads of a tool's zone on the liver
        N, comm = self._x.getSize(), self.body.comm
        Bt = PETSc.Mat().createAIJ(((None, k), (no, N)), comm=comm)
        Bt.setPreallocationNNZ((k, k))  # generous: rows are short and few
        Bt.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
        for i, j, v in zip(loads.row, loads.col, loads.data, strict=True):
            Bt.setValue(int(j), int(i), v, addv=PETSc.InsertMode.ADD_VALUES)
        Bt.assemble()
        B = PETSc.Mat().createTranspose(Bt)
        X = PETSc.Mat().createDense(((no, N), (None, k)), comm=comm)
        X.setUp()
        X.assemble()
        try:
            self.ksp.getPC().getFactorMatrix().matSolve(B, X)
            out = np.array(X.getDenseArray(), copy=True)
        finally:
            for m in (B, Bt, X):
                m.destroy()
        if not np.all(np.isfinite(out)):
            raise LinearSolveError("the tangent response is not finite (a singular tangent?)")
        return np.where(self.free[:, None], out, 0.0)
