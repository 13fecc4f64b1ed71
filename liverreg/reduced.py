"""The reduced functional Phi(c) = J(u(c)) + R(c) and its adjoint gradient.

One evaluation solves the direct model for the load of the control, evaluates
the misfit, and solves the adjoint system grad F(u)^T p = dJ/du; the derivative
is B^T p + dR/dc (B the control-to-load map). For a linear model with a small
control (tens of nodes, as on a tool's contact zone) the factorised model's
response to every control dof is computed once, so an evaluation is a dense
product and a closest-point query: exact, and far faster than two solves.
"""

from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
from numpy.typing import ArrayLike

from .control import Control, Regularisation
from .forward import BLOCK_ENTRIES, ForwardModel
from .misfit import LinearSurface, Misfit
from .pointcloud import Cloud

#: "auto" uses the reduced operator for linear models up to this many control dofs
DENSE_LIMIT = 600
#: ... and while its arrays take at most this many bytes: they hold the whole
#: displacement's response (3 n_nodes x control size), 0.34 GB for the sparse
#: application's liver (3829 nodes, 3732 control values); a finer mesh's would take
#: GBs and its precomputation minutes, where a solve per evaluation takes milliseconds
DENSE_BYTES = 2**30
#: equilibria of recent evaluations kept (nonlinear model; a state each, 90 kB on the
#: 3829-node liver): enough that an accepted iterate, asked for again at each L-BFGS-B
#: iteration, outlives the line search's trial points
STATES_KEPT = 32
#: the arrays of a reduced operator (shared by functionals on one model, see ``share``)
_OPERATOR = ("_u0", "_surface", "_X", "_u0_owned")


def _global_dofs(model: ForwardModel) -> int:
    """The model's displacement dofs over all ranks (the same on every rank)."""
    return 3 * model.u.function_space.dofmap.index_map.size_global


def dense_fits(model: ForwardModel, size: int) -> bool:
    """Whether a reduced operator of ``size`` control dofs on ``model`` keeps within
    `DENSE_BYTES` (the global count: the same answer on every rank)."""
    return _global_dofs(model) * size * 8 <= DENSE_BYTES


class ReducedFunctional:
    """Phi(c) -> (value, derivative), the central object of a registration.

    Args:
        model: the direct model.
        control: the control parametrisation.
        misfit: the data term, this functional's own: its cloud is the functional's
            (``set_points`` on one functional would change the cloud of another
            built on the same misfit).
        regularisation: optional Tikhonov / surface-gradient penalty.
        reduced_operator: ``"auto"``, True or False: whether to precompute the
            exact linear response of the matching surface to each control dof;
            ``"auto"``: for a linear material with at most `DENSE_LIMIT` control dofs,
            within `DENSE_BYTES`.
        cache_size: how many recent evaluations are kept; a repeated control
            returns without solving.
        share: another functional on the same model and control whose reduced
            operator this one reuses instead of building its own (it depends on
            the model, the control and the matching zone, not on the cloud).

    Attributes:
        evaluations: number of evaluations actually computed (not from the cache).
        timings: seconds spent in "forward", "misfit", "adjoint" and "setup".
    """

    def __init__(self, model: ForwardModel, control: Control, misfit: Misfit,
                 regularisation: Regularisation | None = None, reduced_operator="auto",
                 cache_size: int = 8, share: ReducedFunctional | None = None):
        if not (model.body is control.body is misfit.body):
            raise ValueError("model, control and misfit must be built on the same body")
        if reduced_operator not in ("auto", True, False):
            raise ValueError("reduced_operator must be 'auto', True or False, "
                             f"got {reduced_operator!r}")
        if reduced_operator is True and not model.material.is_linear:
            raise ValueError("the reduced operator is exact only for a linear material")
        self.model, self.control, self.misfit = model, control, misfit
        self._regularisation = regularisation
        self.evaluations = 0
        self.timings = {"setup": 0.0, "forward": 0.0, "misfit": 0.0, "adjoint": 0.0}
        # value, gradient and the misfit's details (`Misfit.last`) the evaluation left
        self._cache: OrderedDict[bytes, tuple[float, np.ndarray, dict]] = OrderedDict()
        self._cache_size = cache_size
        self._cloud = misfit.version  # the misfit's cloud the cache is of
        self._state = None  # the control the model's state was last solved for
        # the equilibria of the recent evaluations (nonlinear model): they do not
        # depend on the cloud, so a new cloud keeps them; `evaluate` and `displacement`
        # start a control solved before from its own instead of from wherever the
        # model is (near a limit point a solve from elsewhere can fail where the
        # first one succeeded)
        self._states: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.dense = reduced_operator is True or (
            reduced_operator == "auto" and model.material.is_linear and control.size <= DENSE_LIMIT
            and dense_fits(model, control.size))
        if share is not None:
            if share.model is not model or share.control is not control or not share.dense \
                    or not np.array_equal(share.misfit.nodes, misfit.nodes):
                raise ValueError("share: a functional with a reduced operator, on the same "
                                 "model, control and matching zone")
            self.dense = True
            for name in _OPERATOR:
                setattr(self, name, getattr(share, name))
        elif self.dense:
            t = time.perf_counter()
            self._build_operator()
            self.timings["setup"] += time.perf_counter() - t

    def _build_operator(self, block: int | None = None) -> None:
        u0 = self.model.solve(None).x.array.reshape(-1, 3).copy()
        if block is None:  # sensitivity's blocks (32 columns at least; global: collective)
            block = max(32, BLOCK_ENTRIES // max(_global_dofs(self.model), 1))
        self._u0 = self.misfit.surface_displacement(u0)
        body, B = self.model.body, self.control.B.tocsc()
        S = np.empty((len(self.misfit.nodes), 3, self.control.size))
        X_all = np.empty((3 * body.n_owned, self.control.size))
        # a block of columns at a time, keeping only the matching-surface rows
        for k in range(0, self.control.size, block):
            cols = slice(k, min(k + block, self.control.size))
            X = self.model.sensitivity(B[:, cols].toarray())  # (3 n_owned, block)
            S[:, :, cols] = self._surface_rows(X)
            X_all[:, cols] = X
        self._X = X_all  # owned dofs: the whole displacement is a product too
        self._u0_owned = u0.ravel()[: X_all.shape[0]].copy()
        self._surface = LinearSurface(self._u0, S.reshape(-1, self.control.size))

    def _surface_rows(self, X: np.ndarray) -> np.ndarray:
        """The matching nodes' rows (n_match, 3, k), on every rank, of owned dof
        columns X (3 n_owned, k)."""
        body, mf = self.model.body, self.misfit
        S = np.empty((len(mf.nodes), 3, X.shape[1]))
        return body.gather_rows(S, mf._pos, X.reshape(body.n_owned, 3, -1)[mf._dofs])

    def tangent_operator(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The state at c and its first-order response to the control.

        Returns:
            The matching nodes' displacement (n_match, 3) and its derivative
            S = d(displacement)/dc (3 n_match, k), node-major, on every rank; the
            derivative of the owned displacement entries X (3 n_owned, k). Exact
            for a linear model; otherwise the tangent's response at the state of c
            (one factorisation and a multi-right-hand-side solve, see
            `ForwardModel.tangent_response`).
        """
        c = self.control.check(c)
        if self.dense:
            return self._surface.displacement(c), self._surface.S, self._X
        u = self.displacement(c)
        s = self.misfit.surface_displacement(u.x.array.reshape(-1, 3))
        X = self.model.tangent_response(self.control.B)
        return s, self._surface_rows(X).reshape(-1, self.control.size), X

    def set_points(self, points: Cloud, weights: ArrayLike | None = None, check: bool = True,
                   name: str | None = None) -> None:
        """Observe another cloud: the misfit's points change, everything else is kept
        (factorisation, reduced operator, the model's state as a warm start).

        Args:
            points, weights, check, name: as for `Misfit.set_points`.
        """
        self.misfit.set_points(points, weights, check, name)
        self._cache.clear()  # the cached values are those of the old cloud

    def surface_displacement(self, c: np.ndarray) -> np.ndarray:
        """Displacement (n_match, 3) of the matching nodes at control c, on every rank."""
        c = self.control.check(c)
        if self.dense:
            return self._surface.displacement(c)
        return self.misfit.surface_displacement(self.displacement(c).x.array.reshape(-1, 3))

    def linearised_surface_response(self, c: np.ndarray, dc: np.ndarray) -> np.ndarray:
        """First-order change (n_match, 3) of the matching nodes' displacement when the
        control moves from c by dc: exact for a linear model; otherwise one solve with
        the tangent at the state of c (symmetric for a hyperelastic energy)."""
        dc = self.control.check(dc)
        if self.dense:
            return (self._surface.S @ dc).reshape(-1, 3)
        self.displacement(c)
        du = self.model.adjoint(self.control.load(dc))  # K^T = K: the tangent response
        local = np.zeros_like(self.model.u.x.array)
        local[: du.size] = du
        return self.misfit.surface_displacement(local.reshape(-1, 3))

    @property
    def regularisation(self):
        """The regularisation R of Phi = J + R (None: none)."""
        return self._regularisation

    @regularisation.setter
    def regularisation(self, value) -> None:
        self._regularisation = value
        self._cache.clear()  # the cached values are those of the old Phi

    def evaluate(self, c: np.ndarray) -> tuple[float, np.ndarray]:
        """Phi(c) and its derivative dPhi/dc (Euclidean, control vector)."""
        self.model._check_open()  # (the precomputed response would still answer)
        c = self.control.check(c)
        if self.misfit.version != self._cloud:  # another cloud, set on the misfit itself
            self._cache.clear()
            self._cloud = self.misfit.version
        key = c.tobytes()
        if key in self._states:
            self._states.move_to_end(key)  # an iterate asked for again stays kept
        if key in self._cache:
            self._cache.move_to_end(key)
            value, grad, _ = self._cache[key]
            return value, grad.copy()
        t0 = time.perf_counter()
        if self.dense:
            # the misfit multiplies only the rows of S near the cloud (forward time
            # is then part of the misfit's)
            t1 = time.perf_counter()
            value, grad = self.misfit.linear_value_and_gradient(self._surface, c)
            t2 = time.perf_counter()
        else:
            load = self.control.load(c)
            if key in self._states:  # solved here before (for another cloud, or evicted)
                self.model.start_from(self._states[key], load)
            u = self.model.solve(load)
            self._state = (self.model.solves, c.copy())
            self._states[key] = u.x.array.copy()
            if len(self._states) > STATES_KEPT:
                self._states.popitem(last=False)
            t1 = time.perf_counter()
            value, dJ = self.misfit.value_and_gradient(u.x.array.reshape(-1, 3))
            t2 = time.perf_counter()
            grad = self.control.gradient(self.model.adjoint(dJ))
        t3 = time.perf_counter()
        r, dr = self.control.regularisation(self.regularisation, c)
        value, grad = value + r, grad + dr
        comm = self.model.body.comm
        if comm.size > 1:  # bit-identical on every rank, so that L-BFGS-B runs in step
            value, grad = comm.bcast((value, grad), root=0)
        self.timings["forward"] += t1 - t0
        self.timings["misfit"] += t2 - t1
        self.timings["adjoint"] += t3 - t2
        self.evaluations += 1
        self._cache[key] = (value, grad.copy(), self.misfit.last)
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return value, grad

    def __call__(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """Phi and its gradient in the variable z that L-BFGS-B sees,
        ``control.to_optimizer(c)`` (sqrt(w) c for the l2 control)."""
        value, grad = self.evaluate(self.control.from_optimizer(np.asarray(z, dtype=float)))
        return value, self.control.optimizer_gradient(grad)

    def projections(self, c: np.ndarray) -> dict:
        """The misfit's details at c (`Misfit.last`: closest points, triangles,
        barycentric coordinates, weights), as an evaluation at c leaves them.

        An answer from the cache leaves the misfit's details of whatever was evaluated
        last; they are formed again only then (one closest-point query).
        """
        c = self.control.check(c)
        self.evaluate(c)
        key = c.tobytes()
        entry = self._cache.get(key)
        if entry is None or entry[2] is not self.misfit.last:
            if self.dense:  # (keeps the misfit's subset on the linear surface)
                self.misfit.linear_value_and_gradient(self._surface, c)
            else:
                self.misfit.surface_value_and_gradient(self.surface_displacement(c))
            if entry is not None:  # c's details are these now
                self._cache[key] = (entry[0], entry[1], self.misfit.last)
        return self.misfit.last

    def misfit_value(self, c: np.ndarray) -> float:
        """J alone at c (without the regularisation)."""
        value, _ = self.evaluate(c)
        r, _ = self.control.regularisation(self.regularisation, self.control.check(c))
        return value - r

    def displacement(self, c: np.ndarray):
        """The model's displacement Function at control c (solved if not the current state)."""
        c = self.control.check(c)
        # the model's state is that of c only if nothing solved since (a failed
        # solve, another functional or the user may have moved it)
        if (self._state is None or self._state[0] != self.model.solves
                or not np.array_equal(self._state[1], c)):
            if self.dense:  # exact, and a product instead of a solve
                u = self.model.u
                u.x.array[: self._X.shape[0]] = self._u0_owned + self._X @ c
                u.x.scatter_forward()
                # a new state of the model: another functional on it (`share`) that
                # wrote its own before must not take this one for it
                self.model.solves += 1
            elif c.tobytes() in self._states:  # an equilibrium solved here before
                self.model.start_from(self._states[c.tobytes()], self.control.load(c))
            else:
                self.model.solve(self.control.load(c))
            self._state = (self.model.solves, c.copy())
        return self.model.u
