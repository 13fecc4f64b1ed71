"""The direct model: static equilibrium F(u) = b of an elastic body, and its adjoint.

The internal force F(u) is the derivative of the strain energy (UFL), the tangent
its derivative again. The external load b is a vector of nodal forces: dead loads
(body force, traction on the loaded zone) assembled once, plus whatever the
control puts on the loaded nodes, so tractions and plain nodal forces share one
code path. PETSc does the solving: a factorisation reused for every right-hand
side and for the adjoint when the model is linear, SNES Newton with line search
and automatic load stepping otherwise.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from . import _compat
from .materials import Material
from .mesh import Body

#: Direct solver defaults: MUMPS Cholesky, overridable through ``petsc_options``.
LINEAR_SOLVER = {"ksp_type": "preonly", "pc_type": "cholesky",
                 "pc_factor_mat_solver_type": "mumps"}
NEWTON = {"snes_type": "newtonls", "snes_linesearch_type": "bt", "snes_rtol": 1e-10,
          "snes_atol": 0.0, "snes_stol": 0.0, "snes_max_it": 30,
          "ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}

_prefixes = itertools.count()


class ConvergenceError(RuntimeError):
    """The nonlinear solve did not converge, even with load stepping."""


class LinearSolveError(RuntimeError):
    """The direct solver failed (e.g. a factorisation error), even after a retry."""


def _set_options(prefix: str, options: dict) -> None:
    opts = PETSc.Options()
    for k, v in options.items():
        opts[prefix + k] = "" if v is None else v


class ForwardModel:
    """Static equilibrium of a body under nodal loads, with its adjoint.

    Args:
        body: the body, with a non-empty ``fixed`` zone.
        material: the constitutive law.
        body_force: optional dead body force (UFL vector expression, N/m^3).
        traction: optional dead traction on the ``loaded`` zone (UFL, Pa).
        dirichlet: displacement imposed on the fixed zone: None (clamped), or a
            callable ``x -> (3, n)`` array / `dolfinx.fem.Function` to interpolate.
        petsc_options: options for PETSc (KSP for a linear material, SNES and its
            KSP otherwise), without a prefix, e.g. ``{"pc_factor_mat_solver_type":
            "superlu_dist"}``.
        quadrature_degree: of the internal energy; P1 strains are cell-wise
            constant, so 1 is exact for every material here.
        load_quadrature_degree: of the dead loads (UFL would otherwise estimate
            a huge degree for non-polynomial expressions).
        max_load_steps: how many load increments a failed Newton solve may be
            split into before `ConvergenceError` is raised.
        load_rtol: Newton also stops when the residual is below this fraction of
            the norm of the loads (sought and current): a warm start's first
            residual can be so small that ``snes_rtol`` alone would ask for less
            than round-off.

    Attributes:
        solves: counts the calls that may have changed the state ``u`` (also
            the failed ones), so that a cached state can be recognised.
    """

    def __init__(self, body: Body, material: Material, body_force=None, traction=None,
                 dirichlet: Callable | fem.Function | None = None,
                 petsc_options: dict | None = None, quadrature_degree: int = 1,
                 load_quadrature_degree: int = 4, max_load_steps: int = 64,
                 load_rtol: float = 1e-11):
        if "fixed" not in body.zones:
            raise ValueError("the body has no fixed zone: equilibrium would not be unique")
        self.body, self.material = body, material
        self.max_load_steps = max_load_steps
        self.load_rtol = load_rtol
        self.solves = 0
        V = body.V
        self.u = fem.Function(V, name="displacement")
        v, du = ufl.TestFunction(V), ufl.TrialFunction(V)
        dx = ufl.dx(domain=body.mesh, metadata={"quadrature_degree": quadrature_degree})
        Fdef = ufl.Identity(3) + ufl.grad(self.u)
        energy = material.psi(Fdef) * dx
        self._residual_ufl = ufl.derivative(energy, self.u, v)
        self._tangent_ufl = ufl.derivative(self._residual_ufl, self.u, du)
        self._residual = _compat.form(self._residual_ufl)
        self._tangent = _compat.form(self._tangent_ufl)

        # Dirichlet condition on every local dof of the fixed nodes
        _, fixed = body.local_dofs(body.zones["fixed"].nodes)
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
        self.prefix = f"liverreg_{next(_prefixes)}_"
        self.residual_history: list[float] = []
        self.newton_iterations = 0
        if material.is_linear:
            self._init_linear(petsc_options or {})
        else:
            self._init_newton(petsc_options or {})
        self._state_load = np.zeros(no)  # the load the current state u balances
        self._solved = False

    # -- set-up -------------------------------------------------------------------
    def _init_linear(self, options: dict) -> None:
        self._A.setOption(PETSc.Mat.Option.SPD, True)
        _set_options(self.prefix, {**LINEAR_SOLVER, **options})
        self.ksp = PETSc.KSP().create(self.body.comm)
        self.ksp.setOptionsPrefix(self.prefix)
        self.ksp.setOperators(self._A)
        self.ksp.setFromOptions()
        self.ksp.setUp()  # the factorisation, once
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
        _set_options(self.prefix, {**NEWTON, **options})
        self.snes = PETSc.SNES().create(self.body.comm)
        self.snes.setOptionsPrefix(self.prefix)
        self._F = self._x.duplicate()
        self.snes.setFunction(self._eval_residual, self._F)
        self.snes.setJacobian(self._eval_tangent, self._A)
        self.snes.setFromOptions()
        self.ksp = self.snes.getKSP()
        self._load = self._x.duplicate()

    # -- callbacks for SNES -------------------------------------------------------
    def _eval_residual(self, snes, x, F) -> None:
        x.copy(self._x)
        _compat.ghost_update_forward(self._x)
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
        # Newton's first tangent, at a warm start, is often the adjoint's last one:
        # leaving the matrix untouched keeps its factorisation too
        if self._state_changed():
            self._assemble_tangent()

    def _state_changed(self) -> bool:
        """Whether u moved since the tangent was assembled, on any rank (collective)."""
        moved = not np.array_equal(self._A_at, self.u.x.array)
        return self.body.comm.allreduce(moved, op=MPI.LOR)

    def _assemble_tangent(self) -> None:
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
            ConvergenceError: when Newton fails even with load stepping.
            ValueError: on a load of the wrong shape or with non-finite values.
        """
        total = self.dead_load if load is None else self.dead_load + self._check_owned(load)
        self.solves += 1
        if self.material.is_linear:
            self._rhs.array[:] = self._lift.array + np.where(self.free, total, 0.0)
            self._linear_solve(self._rhs, self._x)
            _compat.ghost_update_forward(self._x)
        else:
            self._solve_nonlinear(total)
        self._state_load = total.copy()
        self._solved = True
        return self.u

    def _linear_solve(self, b, x, transpose: bool = False) -> None:
        """One solve with the current factorisation; a failed one is retried once
        on a fresh factorisation, then raises rather than leave inf in x."""
        for attempt in range(2):
            (self.ksp.solveTranspose if transpose else self.ksp.solve)(b, x)
            reason = self.ksp.getConvergedReason()
            if reason >= 0:
                return
            info = ""
            try:
                F = self.ksp.getPC().getFactorMatrix()
                info = f", MUMPS INFOG(1) = {F.getMumpsInfog(1)}"
            except Exception:  # noqa: BLE001 - not MUMPS, or no factor yet
                pass
            if attempt == 0:
                self.ksp.reset()  # drop the factorisation; set it up anew
                self.ksp.setOperators(self._A)
                self.ksp.setFromOptions()
        raise LinearSolveError(f"the direct solve failed twice (KSP reason {reason}{info}); "
                               "try other PETSc options, e.g. mat_mumps_icntl_14: 200")

    def solve_forces(self, forces: np.ndarray | None) -> fem.Function:
        """Solve under nodal forces (n_input, 3) given in the node order of the input file."""
        forces = np.asarray(forces, dtype=float)
        if forces.shape != (self.body.n_input, 3):
            raise ValueError(f"nodal forces must be ({self.body.n_input}, 3) in input node "
                             f"order, got {forces.shape}")
        return self.solve(self.body.from_input_order(forces)[: self.body.n_owned].ravel())

    def _check_owned(self, v) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        n = 3 * self.body.n_owned
        if v.shape != (n,):
            hint = " (input-order forces go to solve_forces)" if v.ndim == 2 else ""
            raise ValueError(f"expected {n} owned dof values, got shape {v.shape}{hint}")
        if not np.all(np.isfinite(v)):
            raise ValueError("non-finite values in a load or adjoint right-hand side")
        return v

    def _newton(self, load: np.ndarray) -> bool:
        self._load.array[:] = load
        # the internal forces are about the load balanced now or the one sought
        sq = np.array([load @ load, self._state_load @ self._state_load])
        scale = np.sqrt(self.body.comm.allreduce(sq, op=MPI.SUM).max())
        atol = max(float(PETSc.Options().getReal(self.prefix + "snes_atol", 0.0)),
                   self.load_rtol * scale, self.residual_floor)
        self.snes.setTolerances(atol=atol)
        x = self._x.copy()
        self.snes.setConvergenceHistory(reset=True)
        self.snes.solve(None, x)
        ok = self.snes.getConvergedReason() > 0
        res, _ = self.snes.getConvergenceHistory()
        self.residual_history = list(res)
        self.newton_iterations += self.snes.getIterationNumber()
        if ok:
            x.copy(self._x)
            _compat.ghost_update_forward(self._x)
        x.destroy()
        return ok

    def _solve_nonlinear(self, target: np.ndarray) -> None:
        start, done, step = self._state_load.copy(), 0.0, 1.0
        last = self.u.x.array.copy()
        while done < 1.0:
            theta = min(1.0, done + step)
            if self._newton(start + theta * (target - start)):
                done, step = theta, 1.5 * step  # grow gently after a success
                last[:] = self.u.x.array
                continue
            self.u.x.array[:] = last
            step /= 2
            if step < 1.0 / self.max_load_steps:
                self._state_load = start + done * (target - start)
                raise ConvergenceError(
                    f"Newton did not converge (PETSc reason {self.snes.getConvergedReason()}) "
                    f"even with load steps of 1/{self.max_load_steps}; the state is left at "
                    f"the last converged one ({done:.3g} of the load). Try a smaller load, "
                    "a stiffer material or other PETSc options.")

    def adjoint(self, rhs: np.ndarray) -> np.ndarray:
        """Solve the adjoint system grad F(u)^T p = rhs at the current state.

        Args:
            rhs: owned entries of dJ/du (3 n_owned,); Dirichlet rows are ignored.

        Returns:
            p, owned entries (3 n_owned,), zero on the fixed dofs.
        """
        if not self._solved:
            raise RuntimeError("solve() must run before adjoint()")
        rhs = self._check_owned(rhs)
        if not self.material.is_linear and self._state_changed():
            # the last Newton tangent was taken one iterate before the solution
            self._assemble_tangent()
            self.ksp.setOperators(self._A)
        self._rhs.array[:] = np.where(self.free, rhs, 0.0)
        p = self._rhs.duplicate()
        self._linear_solve(self._rhs, p, transpose=True)
        out = p.array.copy()
        p.destroy()
        return out

    def sensitivity(self, loads: np.ndarray) -> np.ndarray:
        """Response K^{-1} B of a linear model to several loads at once.

        Args:
            loads: owned nodal loads, (3 n_owned, k), without dead loads.

        Returns:
            Owned displacement entries (3 n_owned, k), zero on the fixed dofs.
        """
        if not self.material.is_linear:
            raise ValueError("the sensitivity matrix is exact only for a linear material")
        loads = np.where(self.free[:, None], np.asarray(loads, dtype=float), 0.0)
        out = np.empty_like(loads)
        b, x = self._rhs.duplicate(), self._rhs.duplicate()
        for k in range(loads.shape[1]):  # one back-substitution per column
            b.array[:] = loads[:, k]
            self._linear_solve(b, x)
            out[:, k] = x.array
        b.destroy()
        x.destroy()
        return out
