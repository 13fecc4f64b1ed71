"""The reduced functional linearised at a solved state, minimised between nonlinear solves.

At an equilibrium of control c0, with s0 the matching nodes' displacement there and
S = ds/dc its exact derivative (the tangent's response to each control dof, one
factorisation and a multi-right-hand-side solve), the linearised functional is

    Phi_lin(c) = J(s0 + S (c - c0)) + R(c),

the misfit kept exact (closest points on the linearly moved surface). At c0 it has
Phi's value and gradient; for a linear model it is Phi. An evaluation is a dense
product and a closest-point query, as with a linear model's reduced operator,
instead of a Newton solve and an adjoint solve: `Tracker` minimises it between the
nonlinear solves of a hyperelastic model (see `liverreg.tracking`).

The factorisation also gives the inertia of the tangent (MUMPS's count of negative
pivots in its symmetric factorisation): ``stable`` says whether the state is a
stable equilibrium, the only kind a body shows.

`LinearisedFunctional.rebased` moves the linearisation to another solved state
without a factorisation: S is kept, s0 becomes the new state's surface, and a linear
term h.(c - c0) makes the gradient at the new c0 Phi's own (from an adjoint solve),
so that the functional agrees with Phi to first order there again, but with the
curvature of the older state (and no word on the new state's stability).
"""

from __future__ import annotations

import copy

import numpy as np
from dolfinx import fem

from .misfit import LinearSurface
from .reduced import ReducedFunctional


class LinearisedFunctional:
    """Phi linearised at c0 (see the module); the interface of `ReducedFunctional`
    that `liverreg.minimize` uses.

    Args:
        rf: the reduced functional (its model is solved at c0 if it is not there).
        c0: the control to linearise at.

    Attributes:
        c0: the control of the linearisation.
        stable: whether its state is a stable equilibrium (None: not known).
        state: the model's displacement array (local, ghosts included) at c0.
        evaluations: evaluations of the linearised functional.
    """

    def __init__(self, rf: ReducedFunctional, c0: np.ndarray):
        self.rf = rf
        self.model, self.control, self.misfit = rf.model, rf.control, rf.misfit
        self.regularisation = rf.regularisation
        self.c0 = self.control.check(c0).copy()
        s0, S, self._X = rf.tangent_operator(self.c0)
        # the model's state at c0 (a product for a precomputed operator, which does not
        # put the model there by itself)
        self.state = rf.displacement(self.c0).x.array.copy()
        self.surface = LinearSurface(s0 - (S @ self.c0).reshape(-1, 3), S)
        #: whether the state at c0 is a stable equilibrium (a positive definite
        #: tangent); None when not known (not a symmetric factorisation, or rebased)
        self.stable = rf.model.tangent_stable()
        #: whether S is the derivative at c0 itself (False once rebased)
        self.exact = True
        self.h = np.zeros(self.control.size)  # the first-order correction of `rebased`
        self.evaluations = 0
        self._u: fem.Function | None = None
        self._last = None  # the last evaluation (see `evaluate`)

    def rebased(self, c: np.ndarray, grad: np.ndarray) -> LinearisedFunctional:
        """The linearisation at the solved state of c with the same S (see the
        module); this one is left as it is.

        Args:
            c: a control; the model is solved there if its state is not c's.
            grad: Phi's gradient at c for the current cloud (an adjoint solve).
        """
        c = self.control.check(c)
        out = copy.copy(self)
        s = self.rf.surface_displacement(c)
        out.state = self.rf.displacement(c).x.array.copy()
        S = self.surface.S
        out.surface = LinearSurface(s - (S @ c).reshape(-1, 3), S)
        out.c0, out.h, out.evaluations, out._u = c.copy(), np.zeros_like(self.h), 0, None
        out._last = None  # this one's, with another surface
        _, g = out.evaluate(c)
        out.h = np.asarray(grad, dtype=float) - g
        out.exact, out.stable, out._last = False, None, None  # kept before h was
        return out

    def evaluate(self, c: np.ndarray) -> tuple[float, np.ndarray]:
        """Phi_lin(c) and its derivative (Euclidean, control vector).

        The last evaluation is kept: L-BFGS-B's callback asks again for the iterate
        it has just evaluated (about half the evaluations of a linearised search).
        It answers only while the misfit's last evaluation is still that one (the
        same cloud, and its projections at c, which callers read afterwards).
        """
        c = self.control.check(c)
        key, last = c.tobytes(), self._last
        if last is not None and last[0] == key and last[1] is self.misfit.last:
            return last[2], last[3].copy()
        value, grad = self.misfit.linear_value_and_gradient(self.surface, c)
        r, dr = self.control.regularisation(self.regularisation, c)
        value, grad = value + r + self.h @ (c - self.c0), grad + dr + self.h
        comm = self.model.body.comm
        if comm.size > 1:  # bit-identical on every rank, so that L-BFGS-B runs in step
            value, grad = comm.bcast((value, grad), root=0)
        self.evaluations += 1
        self._last = (key, self.misfit.last, value, grad.copy())
        return value, grad

    def projections(self, c: np.ndarray) -> dict:
        """The misfit's details at c (`Misfit.last`), as an evaluation at c leaves them
        (evaluated again only if another evaluation has replaced them)."""
        self.evaluate(c)
        return self.misfit.last

    #: Phi_lin and its gradient in the variable z that L-BFGS-B sees (as for Phi)
    __call__ = ReducedFunctional.__call__

    def misfit_value(self, c: np.ndarray) -> float:
        """J of the linearised surface at c (without the regularisation)."""
        c = self.control.check(c)
        return ReducedFunctional.misfit_value(self, c) - self.h @ (c - self.c0)

    def surface_displacement(self, c: np.ndarray) -> np.ndarray:
        """The linearised displacement (n_match, 3) of the matching nodes at c."""
        return self.surface.displacement(self.control.check(c))

    def linearised_surface_response(self, c: np.ndarray, dc: np.ndarray) -> np.ndarray:
        """The matching nodes' motion (n_match, 3) when the control moves by dc (exact
        here: the functional is linear in the surface)."""
        return (self.surface.S @ self.control.check(dc)).reshape(-1, 3)

    def displacement(self, c: np.ndarray) -> fem.Function:
        """The linearised displacement field at c (a Function of its own; the model's
        state is not touched)."""
        c = self.control.check(c)
        if self._u is None:
            self._u = fem.Function(self.model.body.V)
        u = self._u
        u.x.array[:] = self.state
        n = self._X.shape[0]
        u.x.array[:n] += self._X @ (c - self.c0)
        u.x.scatter_forward()
        return u


__all__ = ["LinearisedFunctional"]
