"""Sparse-data registration: rigid pre-alignment, then elastic registration that stops at the noise.

The pipeline (`SparseRegistration.register`):

1. Rigid: trimmed ICP of the matching surface onto the cloud (`liverreg.rigid`),
   skippable or replaced by a user's 4x4 transform. The cloud is mapped into the
   model frame by its inverse, and the transform is composed into every output.
2. Elastic: optimal control of the traction on the loaded (posterior) zone with
   the ``l2`` inner product (L-BFGS-B steps are those of L2(loaded surface): the
   smooth, mesh-independent loads come first), started from zero load, and
   stopped by the discrepancy principle (Morozov): at the noise level. Fitting
   closer than the noise can only fit the noise; early stopping of a
   gradient-type iteration is itself a regularisation, whose parameter (the
   iteration count) this rule chooses from the data. ``sigma`` is the noise
   given by the user, or else estimated from the cloud's own roughness
   (`estimate_noise`), combined in quadrature with the roughness of the model's
   own faceted surface (`SparseRegistration.discretisation_error`): sigma_eff,
   the RMS distance the true deformation itself would leave. The rule:

   * stop at the first iterate whose RMS distance is at most tau sigma_eff,
     tau = 1.15 (the estimate's own error, a few per cent for a few hundred
     points, and the chi-square spread of the RMS);
   * that bound comes no higher than the RMS distance of the rigid-only fit
     (times sqrt(m / (m - 6)) for its 6 parameters): a rigid motion of the
     undeformed surface that fits the cloud better than tau x sigma shows the
     noise floor to be lower than estimated;
   * `MAX_ITERATIONS` (60) bounds the stage: a time budget (2 s per case), not
     a criterion;
   * optionally (``whiteness=True``), inside the band [sigma_eff / tau, tau
     sigma_eff] the stop waits for white residuals (`ResidualWhiteness`:
     Moran's I of the residual vectors on the cloud's 8-nearest-neighbour graph
     not above chance at 2 standard deviations), below the band it stops: a
     load that leaves a smooth misfit of a fraction of a millimetre has the RMS
     of a good fit, but that misfit correlates neighbouring points, noise does
     not. Not the default: the residuals of a faceted model are correlated too,
     so on clean clouds the test never passes and the time budget decides
     (measured mixed: better on the phantom and on the aligned liver
     development sets, worse on the seeded liver sets; see the README).
   * or (``stop="cv"``) no noise level at all: the iteration count whose
     registration best predicts held-out patches of the cloud, by 5-fold
     cross-validation (`SparseRegistration.cross_validate`). Lower TRE on every
     set measured, but six runs of the stage: not the default within the time
     budget.

   * when the pose is unknown (the rigid stage is an ICP), it is estimated with
     the load rather than frozen at the ICP of the undeformed surface, which
     on a partial cloud soaks up part of the deformation (the swing about the
     small fixed zone) and then leaves the elastic stage a pose to undo:
     `PoseProjectedFunctional` projects the pose out (variable projection: at
     every evaluation the deformed surface is re-aligned by ICP, warm-started;
     the gradient is the adjoint one at the optimal pose by the envelope
     theorem). The pose has a flat prior and is fitted fully, the load is
     regularised by the early stop: what a rigid motion explains is pose.
     With a known pose (``rigid=False`` or a given transform) it stays fixed.
3. Outputs: registered node positions and displacement in input order (both in
   the cloud frame, the transform composed), traction, resultant force, the
   misfit history; targets are mapped by `SparseResult.map`.

The fictive-spring baseline (`SparseRegistration.spring_baseline`) is the classic
non-rigid ICP on a finite element model: each cloud point is tied by a spring of
stiffness k to its closest point of the deformed matching surface, the body is
solved to equilibrium with those springs (same model, same fixed zone), the
closest points are taken again, and so on until the surface stops moving.
"""

from __future__ import annotations

import copy
import logging
import numbers
import os
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import igl
import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc
from scipy.spatial import cKDTree
from scipy.stats import chi2, norm

from ._mpi import on_root
from .checks import format_length, spread
from .control import Control, SobolevControl
from .forward import LINEAR_SOLVER, ForwardModel, _set_options
from .materials import LinearElastic, Material
from .mesh import Body
from .misfit import Misfit, check_loss, load_points, point_weights
from .optimize import RegistrationResult, minimize
from .pointcloud import CloudError
from .reduced import ReducedFunctional, dense_fits
from .rigid import RigidResult, apply_transform, as_transform, icp, invert
from .synthetic import sample_on_triangles, triangle_areas
from .targets import TargetInterpolator, tre
from .zones import boundary_triangles, outward_normals

log = logging.getLogger(__name__)

#: Discrepancy-principle factor: stop at RMS distance <= TAU * sigma.
TAU = 1.15
#: Iterations of the elastic stage when no stop comes first: the time budget of an
#: intra-operative registration (2 s per case at about 30 ms per iteration on a
#: 4k-node liver), not a convergence criterion.
MAX_ITERATIONS = 60
#: Neighbours of the local quadric fits of `estimate_noise`.
NOISE_NEIGHBOURS = 24
#: Neighbours of each cloud point in the residual-whiteness test (`ResidualWhiteness`).
WHITENESS_NEIGHBOURS = 8
#: One-sided significance (in standard deviations) of the whiteness test: residuals are
#: called white unless their neighbour correlation is this many s.d. above chance.
WHITENESS_Z = 2.0
#: Folds of the cross-validated stop (``stop="cv"``): each holds out a fifth of the cloud.
CV_FOLDS = 5
#: Fewest points a fold may hold out.
CV_MIN_POINTS = 10
#: The stopping rules of `SparseRegistration.register`.
STOPS = ("discrepancy", "cv")
#: The spring stiffnesses (N/m per cloud point) `SparseRegistration.tune_springs` tries,
#: a log grid, for a body of Young's modulus and a cloud of point spacing
#: `SPRING_REFERENCE` (20 kPa, 5 mm: the benchmark's liver); `spring_grid` scales it.
SPRING_GRID = (0.3, 1.0, 3.0, 10.0, 30.0, 100.0)
SPRING_REFERENCE = (20e3, 0.005)
#: the spring baseline's reason when it converged
SPRINGS_CONVERGED = "the surface stopped moving"
#: The spring baseline's closest-point updates at most, and its stop (the surface moves
#: by less than this fraction of its largest displacement), as the benchmark runs it.
SPRING_UPDATES, SPRING_TOL = 15, 1e-2
#: Neighbours of the density estimate of `point_spacing`.
SPACING_NEIGHBOURS = 8


class ResidualWhiteness:
    """Is a residual field on a cloud spatially white? Moran's I on the cloud's k-NN graph.

    ``I = (m / S0) sum_ij w_ij r_i . r_j / sum_i |r_i|^2`` with w the symmetric
    k-nearest-neighbour adjacency of the cloud (S0 = sum w). Residuals that are
    noise are independent from point to point: I is then about -1/(m - 1), with
    the standard deviation of Moran's test under normality (S0, S1, S2 of w); a
    part of the deformation not yet explained is smooth along the surface and
    correlates neighbours (I near 1). `z` is the standardised statistic.

    Args:
        cloud: (m, 3) points (any rigid frame: only the graph is kept).
        k: neighbours per point.
    """

    def __init__(self, cloud: np.ndarray, k: int = WHITENESS_NEIGHBOURS):
        cloud = np.asarray(cloud, dtype=float)
        m = len(cloud)
        k = min(int(k), m - 1)
        if k < 1:
            raise ValueError("the whiteness test needs at least 2 points")
        _, nbr = cKDTree(cloud).query(cloud, k=k + 1)
        rows = np.repeat(np.arange(m), k)
        W = sp.coo_matrix((np.ones(m * k), (rows, nbr[:, 1:].ravel())), shape=(m, m)).tocsr()
        self.W = ((W + W.T) > 0).astype(float).tocsr()
        s0 = self.W.sum()
        s1 = 2.0 * s0  # 1/2 sum (w_ij + w_ji)^2 for a symmetric 0/1 matrix
        s2 = float(np.sum((2.0 * np.asarray(self.W.sum(axis=1)).ravel()) ** 2))
        self.m, self.s0 = m, s0
        self.expected = -1.0 / (m - 1)
        var = (m * m * s1 - m * s2 + 3 * s0 * s0) / ((m * m - 1) * s0 * s0) - self.expected**2
        self.std = float(np.sqrt(max(var, 1e-300)))

    def moran(self, residuals: np.ndarray) -> float:
        """Moran's I of (m, 3) residual vectors (or (m,) scalars)."""
        r = np.asarray(residuals, dtype=float).reshape(self.m, -1)
        den = float(np.sum(r * r))
        if den == 0:
            return self.expected
        return float(np.sum(r * (self.W @ r)) / den * self.m / self.s0)

    def z(self, residuals: np.ndarray) -> float:
        """Standardised Moran's I: (I - E I) / sd I under white residuals."""
        return (self.moran(residuals) - self.expected) / self.std


def _check_pose_loss(loss: str) -> None:
    """Refuse a loss a pose fitted with the load cannot go with: the pose minimises the
    misfit only if the ICP fits the same (weighted least squares) sum."""
    if loss == "huber":
        raise ValueError("a pose fitted with the load (refine_pose; the pose projection's "
                         "ICP) is a weighted least squares fit: loss='huber' cannot go with "
                         "it; use loss='trimmed', or give the pose (rigid=False or a "
                         "transform)")


#: a trimmed loss's outliers, for its noise level: points beyond this many sigma of the
#: surface (noise alone puts 0.27 % there)
OUTLIER_Z = 3.0


def fitted_noise_ratio(loss: str = "l2", trim: float = 0.1, delta: float | None = None,
                       sigma: float = 1.0) -> float:
    """The RMS distance of noise alone over the points a loss fits, over sigma.

    A point's distance to the surface is then |z|, z ~ N(0, sigma^2) along the normal.
    The l2 loss fits every point: 1. The trimmed loss fits the 1 - trim nearest, |z| <=
    c sigma with c = Phi^-1(1 - trim / 2); Huber's quadratic part |z| <= delta, c =
    delta / sigma. Over those, E[z^2] = sigma^2 (1 - 2 c phi(c) / P(|z| <= c)): the level
    the RMS of the fitted points (`Misfit.fit_rms`) reaches, 0.79 sigma at trim 0.1.
    """
    if loss == "trimmed":
        if trim <= 0:
            return 1.0
        c = float(norm.ppf(1.0 - trim / 2.0))
    elif loss == "huber":
        if not (delta is not None and delta > 0 and sigma > 0):
            raise ValueError("the huber loss needs delta > 0 and sigma > 0")
        c = delta / sigma
    else:
        return 1.0
    inside = 2.0 * norm.cdf(c) - 1.0
    return float(np.sqrt(max(1.0 - 2.0 * c * norm.pdf(c) / inside, 0.0)))


def estimate_noise(cloud: np.ndarray, k: int = NOISE_NEIGHBOURS) -> float:
    """Noise level (standard deviation per coordinate, m) of a cloud sampled on a smooth surface.

    For each point, a quadric height function ``h = a + b x + c y + d x^2 + e xy + f y^2``
    is fitted by least squares to it and its k-1 nearest neighbours, in the frame of
    their principal axes (h along the smallest). The surface is smooth at the scale
    of the neighbourhood, so what the quadric cannot explain is the noise along the
    normal, which for isotropic noise has the per-coordinate standard deviation:
    ``s_i^2 = RSS_i / (k - 6)`` is unbiased. The estimate is the median of the s_i^2
    (robust to outliers and to the few neighbourhoods across an edge of the
    surface), divided by the median of chi2(k-6)/(k-6), its value for pure noise.
    """
    cloud = load_points(cloud)
    m = len(cloud)
    k = min(int(k), m)
    if k < 10:
        raise ValueError(f"estimating the noise needs at least 10 points, got {m}")
    _, nbr = cKDTree(cloud).query(cloud, k=k)
    Q = cloud[nbr] - cloud[nbr].mean(axis=1, keepdims=True)  # (m, k, 3)
    _, _, Vt = np.linalg.svd(Q, full_matrices=False)
    loc = np.einsum("mkj,mij->mki", Q, Vt)  # principal coordinates, 3rd = normal
    x, y, h = loc[..., 0], loc[..., 1], loc[..., 2]
    A = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
    AtA = np.einsum("mki,mkj->mij", A, A)
    Atb = np.einsum("mki,mk->mi", A, h)
    # tiny ridge for degenerate (collinear) neighbourhoods; negligible otherwise
    ridge = 1e-12 * np.trace(AtA, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    sol = np.linalg.solve(AtA + ridge, Atb[..., None])[..., 0]
    rss = np.sum((h - np.einsum("mki,mi->mk", A, sol)) ** 2, axis=1)
    dof = k - 6
    s2 = rss / dof
    return float(np.sqrt(np.median(s2) / (chi2.median(dof) / dof)))


def spatial_folds(points: np.ndarray, k: int, iterations: int = 50) -> np.ndarray:
    """Split a cloud into k compact patches: labels 0..k-1 (k-means, deterministic).

    Farthest-point seeding, then Lloyd iterations: the same cloud always gives the
    same folds (no random seed), and each fold is a contiguous piece of the seen
    surface, so that holding it out asks the model to extrapolate, as the targets
    inside the organ do, rather than to interpolate between neighbouring points.

    Args:
        points: (m, 3) the cloud.
        k: the number of folds, 1 <= k <= m.
        iterations: at most this many Lloyd iterations.

    Returns:
        (m,) the fold of each point.
    """
    P = np.asarray(points, dtype=float)
    k = int(k)
    if not 1 <= k <= len(P):
        raise ValueError(f"cannot split {len(P)} points into {k} folds")
    centres = [int(np.argmax(np.linalg.norm(P - P.mean(axis=0), axis=1)))]
    d = np.linalg.norm(P - P[centres[0]], axis=1)
    for _ in range(k - 1):
        centres.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(P - P[centres[-1]], axis=1))
    C = P[centres]
    labels = np.full(len(P), -1)
    for _ in range(iterations):
        new = cKDTree(C).query(P)[1]
        if np.array_equal(new, labels):
            break
        labels = new
        C = np.array([P[labels == j].mean(axis=0) if np.any(labels == j) else C[j]
                      for j in range(k)])
    return labels


class SparseFunctional(ReducedFunctional):
    """A `ReducedFunctional` that remembers the control of its last call (for the stop)
    and gives the closest-point residuals there.

    Args:
        model, control, misfit: as for `ReducedFunctional`.
        pose: 4x4 transform model -> cloud frame of the misfit's points (fixed here;
            `PoseProjectedFunctional` fits it at every evaluation).
    """

    def __init__(self, model, control, misfit, *, pose=None, **kw):
        super().__init__(model, control, misfit, **kw)
        self.pose = np.eye(4) if pose is None else as_transform(pose)

    def __call__(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        c = self.control.from_optimizer(np.asarray(z, dtype=float))
        #: the control of the last call: `minimize` calls at an iterate just before
        #: handing it to its callback, so a stopping rule reads the iterate here
        self.last_control = c
        value, grad = self.evaluate(c)
        return value, self.control.optimizer_gradient(grad)

    def _closest(self, c: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Squared distances and closest points of y (model frame) on the surface at c."""
        return self._closest_on(self.surface_displacement(c), y)

    def _closest_on(self, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same on the matching surface moved by u (n_match, 3)."""
        X = np.ascontiguousarray(self.misfit.reference + u)
        d2, _, proj = igl.point_mesh_squared_distance(np.ascontiguousarray(y), X,
                                                      self.misfit.triangles)
        return np.asarray(d2, dtype=float), proj

    def residuals(self, c: np.ndarray) -> np.ndarray:
        """Closest-point residuals (m, 3), surface point minus cloud point, at control c."""
        y = self.observed(c)
        return self._closest(c, y)[1] - y

    def observed(self, c: np.ndarray) -> np.ndarray:
        """The cloud in the model frame at control c (fixed here; see the pose projection)."""
        return self.misfit.points

    def pose_of(self, c: np.ndarray) -> np.ndarray:
        """The pose (4x4, model -> cloud) at control c: fixed here."""
        return self.pose.copy()

    def squared_distances_along(self, controls: list[np.ndarray],
                                points: list[np.ndarray]) -> list[np.ndarray]:
        """Squared distances of points (model frame, one array per control) to the
        surface at each control: on a precomputed response the surfaces of all the
        controls come from one matrix product (a path of iterates scored after the
        run, many times cheaper than a product per iterate); without one, from each
        control's state (solved again if it is not the model's: score a path as it
        goes there)."""
        if not self.dense or not controls:
            return [self._closest(c, y)[0] for c, y in zip(controls, points, strict=True)]
        surface = self._surface
        U = surface.S @ np.column_stack([self.control.check(c) for c in controls])
        return [self._closest_on(surface.u0 + U[:, j].reshape(-1, 3), y)[0]
                for j, y in enumerate(points)]


class PoseProjectedFunctional(SparseFunctional):
    """Phi(c) = min over rigid poses T of J(u(c); T^-1 cloud): the pose projected out.

    Variable projection (Golub & Pereyra) of the joint problem in (pose, load):
    the pose has a flat prior (a misalignment is anything up to a few degrees and
    centimetres), so it is minimised fully, by ICP of the *deformed* matching
    surface onto the cloud at every evaluation (from the pose of the last accepted
    iterate, `accept`, so that within a line search Phi is a function of the
    control alone and along the path the pose is followed continuously); only
    the load is regularised (by the early stop). The ICP
    minimises the same sum of squared closest-point distances as the misfit
    (no trimming, unless the misfit trims), so by the envelope theorem the
    derivative of Phi is that of J at the optimal pose: the ordinary adjoint
    gradient. Each evaluation's pose is kept with it (`pose_of`).

    Args:
        model, control, misfit: as for `ReducedFunctional`; the misfit's points
            are replaced at each evaluation by the cloud mapped by the pose.
        cloud: (m, 3) the cloud in its own frame.
        pose: 4x4 initial transform model -> cloud (e.g. the rigid stage's ICP).
        icp_options: passed to `liverreg.rigid.icp` (defaults: no trimming,
            30 iterations, relative decrease tolerance 1e-10).
    """

    def __init__(self, model, control, misfit, cloud, pose, icp_options=None, **kw):
        _check_pose_loss(misfit.loss)
        super().__init__(model, control, misfit, **kw)
        self.cloud = np.asarray(cloud, dtype=float)
        self.pose = as_transform(pose)
        #: where every ICP starts: the initial pose, then the pose of the last iterate
        #: `accept` was given (a continuation along the optimiser's path)
        self.start_pose = self.pose.copy()
        trim = misfit.trim if misfit.loss == "trimmed" else 0.0
        self.icp_options = {"trim": trim, "max_iterations": 30, "rtol": 1e-10, "tol": 1e-12,
                            **(icp_options or {})}
        zone = model.body.zones["matching"]
        self._nodes = np.unique(zone.triangles)
        self._tris = np.searchsorted(self._nodes, zone.triangles)
        self._poses: dict[bytes, tuple[float, np.ndarray, np.ndarray]] = {}

    def evaluate(self, c: np.ndarray) -> tuple[float, np.ndarray]:
        c = self.control.check(c)
        key = c.tobytes()
        if key in self._poses:
            value, grad, self.pose = self._poses[key]
            return value, grad.copy()
        X = self.model.body.input_points[self._nodes] + self.surface_displacement(c)
        # from the last accepted iterate's pose, never from the last evaluation's: a warm
        # start from wherever the last trial point left it made Phi depend on the order
        # of the evaluations (L-BFGS-B's line search, seeing no consistent decrease,
        # quit after 2-3 iterations on clean clouds); from the initial pose every time,
        # the ICP of a surface deformed far from it can end in another basin, and Phi
        # jumps between nearby controls (34 evaluations in one line search)
        # weighted as the misfit is (e.g. a cross-validation fold's held-out points play
        # no part in its pose): the pose is then the misfit's minimiser, as the gradient
        # (the envelope theorem) needs
        w = self.misfit.weights
        self.pose = icp(self.cloud, X, self._tris, init=self.start_pose,
                        weights=None if np.all(w == w[0]) else w, **self.icp_options).matrix
        # the user's cloud, checked once, moved by a pose fitted to a deformed surface: a
        # trial load far off can put it far from the undeformed one, which is no error
        self.set_points(apply_transform(invert(self.pose), self.cloud), self.misfit.weights,
                        check=False)
        value, grad = super().evaluate(c)
        self._poses[key] = (value, grad.copy(), self.pose.copy())
        if len(self._poses) > 4 * self._cache_size:
            self._poses.pop(next(iter(self._poses)))
        return value, grad

    def projections(self, c: np.ndarray) -> dict:
        """The misfit's details at c, with the cloud moved by the pose c was evaluated
        with (a kept answer leaves the points of whatever pose came last; fitting the
        pose again could find another, since the ICP's start follows `accept`)."""
        c = self.control.check(c)
        kept = self._poses.get(c.tobytes())
        if kept is None:
            self.evaluate(c)
            return self.misfit.last
        self.pose = kept[2].copy()
        self.set_points(apply_transform(invert(self.pose), self.cloud), self.misfit.weights,
                        check=False)
        return super().projections(c)

    def accept(self, c: np.ndarray) -> None:
        """Start the next evaluations' ICPs from the pose at c (an accepted iterate).

        Within one line search every trial starts from the same pose, so Phi is a
        function of the control there; along the path the pose is followed
        continuously instead of being found again from the initial one.
        """
        self.start_pose = self.pose_of(c)

    def pose_of(self, c: np.ndarray) -> np.ndarray:
        """The optimal pose (4x4, model -> cloud) at control c."""
        self.evaluate(c)
        return self.pose.copy()

    def observed(self, c: np.ndarray) -> np.ndarray:
        return apply_transform(invert(self.pose_of(c)), self.cloud)


def seen_thickness(body: Body) -> float:
    """The organ's mean thickness under its seen face: volume / area of the matching zone (m).

    For a slab seen from one side this is its thickness; it is the distance
    through which a load on the hidden face reaches the seen one.
    """
    P, tets = body.input_points, body.input_cells
    p = P[tets]
    vol = np.abs(np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                           p[:, 3] - p[:, 0])).sum() / 6.0
    area = triangle_areas(P, body.zones["matching"].triangles).sum()
    return float(vol / area)


def view_zones(points: np.ndarray, tets: np.ndarray, fixed_nodes: np.ndarray,
               view=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a boundary into the face a camera sees and the hidden face.

    Args:
        points, tets: the mesh in input numbering.
        fixed_nodes: input indices of the fixed zone (kept out of both faces).
        view: unit vector towards the camera (outward normal of the seen side),
            or None: the organ's thinnest principal axis (an organ lying in the
            abdomen, a liver, is thinnest antero-posteriorly), oriented away
            from the fixed zone (the veins and ligaments that hold a liver
            attach it posteriorly).

    Returns:
        (seen triangles, hidden triangles, view): boundary triangles with an
        outward normal towards the camera (n . view > 0), the others, both
        without a fixed node, and the view vector used.
    """
    points, tets = np.asarray(points, float), np.asarray(tets, np.int64)
    fixed_nodes = np.asarray(fixed_nodes, np.int64)
    if view is None:
        used = np.unique(tets)
        c = points[used].mean(axis=0)
        _, vec = np.linalg.eigh(np.cov((points[used] - c).T))
        view = vec[:, 0]
        if (points[fixed_nodes].mean(axis=0) - c) @ view > 0:
            view = -view
    view = np.asarray(view, float) / np.linalg.norm(view)
    bnd, opp = boundary_triangles(tets)
    n = outward_normals(points, bnd, opp)
    free = ~np.isin(bnd, fixed_nodes).any(axis=1)
    seen = (n @ view > 0) & free
    return bnd[seen], bnd[~seen & free], view


#: what `SparseRegistration.register` passes on to its `Misfit`
MISFIT_OPTIONS = {"weights", "loss", "delta", "trim"}


@dataclass
class SparseResult:
    """What a sparse-data registration found.

    Attributes:
        method: "rigid", "optimal-control" or "springs".
        transform: 4x4 rigid transform model frame -> cloud frame used.
        rigid: the ICP result (None when skipped or given).
        displacement: (n_input, 3) elastic displacement in the model frame.
        positions: (n_input, 3) registered node positions in the cloud frame.
        noise: the noise level used by the stopping rule (m), and whether it
            was estimated from the cloud (``noise_estimated``).
        discrepancy: the upper edge of the noise band (m): the RMS distance below
            which the elastic stage stops once its residuals are white.
        whiteness: Moran's z of the residuals at each iterate inside the noise band.
        cross_validation: with ``stop="cv"``, the held-out RMS distance per
            iteration count (m; see `SparseRegistration.cross_validate`).
        rms_history: RMS distance of the cloud to the surface per iteration (m).
        reason: why the elastic stage stopped.
        control, nodal_forces, force: the load found (optimal control: the control
            vector, a traction in Pa on the control nodes for the ``l2`` control;
            nodal forces in input order, N; resultant, N; springs: the spring
            forces), in the model frame, as ``displacement``
            (`liverreg.results.to_cloud_frame` turns them into the cloud's, as the
            command line writes them).
        iterations: L-BFGS-B iterations of the elastic stage (0 when it stopped at
            its start); ``rms``: the last RMS distance (m).
        time, timings: wall-clock seconds, in total and per stage.
        registration: the `RegistrationResult` of the elastic stage, if any.

    A result pickles without its body (a mesh does not): `map` then takes a
    `TargetInterpolator` of the body, not points.
    """

    method: str
    transform: np.ndarray
    rigid: RigidResult | None
    displacement: np.ndarray
    positions: np.ndarray
    noise: float | None = None
    noise_estimated: bool = False
    discrepancy: float | None = None
    whiteness: list[float] = field(default_factory=list)
    cross_validation: np.ndarray | None = None
    rms_history: list[float] = field(default_factory=list)
    reason: str = ""
    control: np.ndarray | None = None
    nodal_forces: np.ndarray | None = None
    force: np.ndarray | None = None
    iterations: int = 0
    time: float = 0.0
    timings: dict = field(default_factory=dict)
    registration: RegistrationResult | None = None
    _body: Body | None = field(default=None, repr=False)

    @property
    def rms(self) -> float:
        return self.rms_history[-1] if self.rms_history else float("nan")

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_body": None}  # (dolfinx's mesh does not pickle)

    def __copy__(self) -> SparseResult:
        return replace(self)  # (a copy keeps the body; only a pickle drops it)

    def __deepcopy__(self, memo: dict) -> SparseResult:
        kept = {k: copy.deepcopy(v, memo) for k, v in self.__dict__.items() if k != "_body"}
        return replace(self, **kept)

    def map(self, points: np.ndarray | TargetInterpolator) -> np.ndarray:
        """Registered positions (cloud frame) of reference points inside the volume."""
        if not isinstance(points, TargetInterpolator) and self._body is None:
            raise ValueError("this result has no body (unpickled, or made by hand): give "
                             "map a TargetInterpolator(body, points) of the registered body")
        interp = points if isinstance(points, TargetInterpolator) else \
            TargetInterpolator(self._body, points)
        return apply_transform(self.transform, interp.positions(self.displacement))


class SparseRegistration:
    """Registration of a body onto partial clouds of its matching surface.

    Built once per mesh (the model's factorisation is shared by every cloud).

    Args:
        body: zones matching (the seen face), loaded (the hidden face where the
            contacts act) and a small fixed zone.
        material: linear elastic (E = 20 kPa, nu = 0.45) by default; any other
            is allowed for the optimal control, the springs need a linear one.
        inner_product: of the control, ``"l2"`` by default (see the module).
        petsc_options: passed to the forward model.
        reduced_operator: ``"auto"`` (default): for a linear material, the response
            of the matching surface to every control dof is computed once here
            (multi-right-hand-side solves of the factorisation: 14 s on the liver,
            before the operation, when the pre-operative model is known), so that
            each evaluation during the registration is a dense product, unless its
            arrays would exceed `liverreg.reduced.DENSE_BYTES` (a finer mesh: a
            forward and an adjoint solve per evaluation instead); True forces it,
            False never.
        control_length: the h1 control's length scale (m; the organ's thickness
            under its seen face, `seen_thickness`, by default); only with
            ``inner_product="h1"``.
        model: an existing `ForwardModel` of ``body`` (and ``material``) to use
            instead of building one (its factorisation and PETSc options); `close`
            then leaves it open, for its owner to close.
    """

    def __init__(self, body: Body, material: Material | None = None,
                 inner_product: str = "l2", petsc_options: dict | None = None,
                 reduced_operator="auto", control_length: float | None = None,
                 model: ForwardModel | None = None):
        for z in ("fixed", "loaded", "matching"):
            if z not in body.zones:
                raise ValueError(f"sparse registration needs a {z} zone on the body")
        t = time.perf_counter()
        self.body = body
        self._own_model = model is None
        if model is not None:
            if model.body is not body or (material is not None and model.material != material):
                raise ValueError(f"model is of {model.material} on its body: give the model of "
                                 "this body (and material)")
            if petsc_options:
                raise ValueError("petsc_options are the given model's: give one or the other")
            model._check_open()
            material = model.material
        self.material = material if material is not None else LinearElastic(20e3, 0.45)
        self.model = model if model is not None else ForwardModel(
            body, self.material, petsc_options=petsc_options)
        if inner_product == "h1":
            self.control_length = (float(control_length) if control_length is not None
                                   else seen_thickness(body))
            self.control = SobolevControl(body, self.control_length)
        else:
            self.control_length = None
            self.control = Control(body, inner_product)
        zone = body.zones["matching"]
        self.surface_nodes = np.unique(zone.triangles)
        self.surface_triangles = np.searchsorted(self.surface_nodes, zone.triangles)
        self.dense = reduced_operator is True or (
            reduced_operator == "auto" and self.material.is_linear
            and dense_fits(self.model, self.control.size))
        self._operator = None
        if self.dense:  # built once: every cloud's functional shares it
            rf = ReducedFunctional(self.model, self.control,
                                   Misfit(body, body.input_points[self.surface_nodes[:3]]),
                                   reduced_operator=True)
            self._operator = rf
        self.setup_time = time.perf_counter() - t
        self._spring_ksp = None
        self._K = None
        self._roughness: dict[float, float] = {}
        # the spring baseline's solver and stiffness go with the registration in serial
        # (as the model's do: `ForwardModel.close`); on several ranks with close()
        self._held: list = []
        if body.comm.size == 1:
            weakref.finalize(self, _destroy, self._held).atexit = False

    def close(self) -> None:
        """Destroy the PETSc objects of the registration and of its model (collective;
        see `ForwardModel.close`). Also ``with SparseRegistration(...) as sr:``."""
        _destroy(self._held)
        self._spring_ksp = self._K = None
        if self._own_model:
            self.model.close()

    def __enter__(self) -> SparseRegistration:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def discretisation_error(self, cloud: np.ndarray) -> float:
        """How far the model's flat triangles are from a smooth surface, seen as noise (m).

        `estimate_noise` of points sampled (a fixed seed) on the matching surface
        at the cloud's density: what a perfect registration of noise-free data of
        the smooth organ would still leave, which the stopping rule adds to the
        noise (in quadrature) rather than ask the model to fit below it.
        """
        k = min(NOISE_NEIGHBOURS, len(cloud))
        r, _ = cKDTree(cloud).query(cloud, k=k)
        density = k / (np.pi * np.median(r[:, -1]) ** 2)  # points per m^2
        key = round(float(np.log(density)), 1)
        if key not in self._roughness:
            tris = self.body.zones["matching"].triangles
            P = self.body.input_points
            area = triangle_areas(P, tris).sum()
            n = int(min(max(density * area, 50), 2e5))
            pts = sample_on_triangles(P, tris, n, np.random.default_rng(0))
            self._roughness[key] = estimate_noise(pts)
        return self._roughness[key]

    # -- stages -----------------------------------------------------------------
    def align(self, cloud: np.ndarray, rigid=True, **icp_options) -> tuple[np.ndarray,
                                                                           RigidResult | None]:
        """The rigid stage: (transform model -> cloud, ICP result or None)."""
        if rigid is True:
            r = icp(cloud, self.body.input_points[self.surface_nodes], self.surface_triangles,
                    **icp_options)
            return r.matrix, r
        if rigid is False or rigid is None:
            return np.eye(4), None
        if np.shape(rigid) != (4, 4):  # (a string, a number: shape ())
            raise ValueError(f"rigid must be True (an ICP), False (aligned already) or a 4x4 "
                             f"model-to-cloud transform, got {rigid!r}")
        return as_transform(rigid), None

    def _result(self, method, T, rigid, u, **kw) -> SparseResult:
        return SparseResult(method=method, transform=T, rigid=rigid, displacement=u,
                            positions=apply_transform(T, self.body.input_points + u),
                            _body=self.body, **kw)

    def rigid_only(self, cloud, rigid=True, **icp_options) -> SparseResult:
        """The rigid stage alone, as a registration result (zero displacement)."""
        t = time.perf_counter()
        cloud = on_root(self.body.comm, load_points, cloud)  # rank 0's
        T, r = self.align(cloud, rigid, **icp_options)
        u = np.zeros((self.body.n_input, 3))
        if r is not None:
            hist = [r.rms_all]
        else:  # the pose given (or none): the cloud's distance to the surface there
            from .results import rms_distance

            hist = [rms_distance(self.body.input_points, apply_transform(invert(T), cloud),
                                 self.body.zones["matching"].triangles)]
        dt = time.perf_counter() - t
        return self._result("rigid", T, r, u, rms_history=hist, time=dt,
                            timings={"rigid": dt}, reason="rigid only")

    def register(self, cloud, noise: float | None = None, rigid=True, tau: float = TAU,
                 maxiter: int = MAX_ITERATIONS, gtol: float = 1e-6, bounds=None,
                 icp_options: dict | None = None, refine_pose: bool | None = None,
                 rigid_bound: bool = True, whiteness: bool = False,
                 whiteness_z: float = WHITENESS_Z, stop: str = "discrepancy",
                 folds: int = CV_FOLDS, **misfit_options) -> SparseResult:
        """Rigid pre-alignment, then optimal control stopped at the noise level (or by
        cross-validation, ``stop="cv"``).

        Args:
            cloud: (m, 3) observed points (cloud frame), or a file of them.
            noise: noise standard deviation per coordinate (m); estimated from the
                cloud (`estimate_noise`) when None; 0 disables the noise stop.
            rigid: True (ICP), False (the cloud is aligned already) or a 4x4
                transform model -> cloud.
            tau: the width of the noise band (>= 1): the RMS distance is at the noise
                level sigma_eff when within [sigma_eff / tau, tau sigma_eff].
            maxiter, gtol: L-BFGS-B limits when the noise stop is not reached
                (`MAX_ITERATIONS`: a time budget).
            bounds: admissible set of the traction (see `liverreg.minimize`).
            icp_options: passed to `liverreg.rigid.icp`.
            refine_pose: estimate the pose jointly with the load
                (`PoseProjectedFunctional`: the pose re-fitted to the deformed
                surface at every evaluation) rather than keep the rigid stage's.
                Default: True when the rigid stage is an ICP (the pose is then
                unknown, and a rigid fit of the undeformed surface absorbs part
                of the deformation), False when the cloud is aligned or a
                transform is given (the pose is known).
            rigid_bound: stop no later than at the RMS distance of the rigid-only
                fit (times sqrt(m / (m - 6)) for its 6 parameters), when that is
                below tau x the noise: a rigid motion fitting the data better
                shows that the noise floor is lower than estimated (an ICP is
                run for it when the rigid stage is skipped).
            whiteness: inside the noise band, stop only once the residuals are
                white (`ResidualWhiteness`): a residual that still correlates
                neighbouring points is deformation not yet explained, however
                close its RMS is to the noise level. False (default): the plain
                discrepancy principle (stop at the band's upper edge).
            whiteness_z: the whiteness test's one-sided level (standard deviations).
            stop: ``"discrepancy"`` (default: the noise band above) or ``"cv"``: the
                iteration count chosen by cross-validation on the cloud itself, no
                noise level needed (`cross_validate`: ``folds`` + 1 runs of the
                elastic stage, the folds on threads at once where they can; ``noise`` and
                ``whiteness`` are refused with it, ``tau`` and ``rigid_bound``
                play no part).
            folds: the cross-validation's folds (``stop="cv"``).
            misfit_options: passed to `Misfit` (weights, loss, delta, trim).
        """
        t0 = time.perf_counter()
        cloud = on_root(self.body.comm, load_points, cloud)  # rank 0's, on every rank
        if len(cloud) < 3:
            raise CloudError(f"the cloud has {len(cloud)} point(s): at least 3 are needed to "
                             "register anything")
        if not (np.isfinite(tau) and tau >= 1):
            raise ValueError(f"tau must be finite and >= 1 (the discrepancy principle), "
                             f"got {tau}")
        if stop not in STOPS:
            raise ValueError(f"stop must be one of {', '.join(STOPS)}, got {stop!r}")
        cv = stop == "cv"
        if cv and (whiteness or noise is not None):
            raise ValueError("stop='cv' uses no noise level and no whiteness test: those are "
                             "the discrepancy stop's")
        # what can be refused is, before the rigid stage's work
        self.model._check_open()
        unknown = set(misfit_options) - MISFIT_OPTIONS
        if unknown:
            raise TypeError(f"register got unexpected arguments {sorted(unknown)} (its "
                            f"Misfit takes {sorted(MISFIT_OPTIONS)})")
        if noise is not None and not (np.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise must be finite and >= 0, got {noise}")
        extent = spread(cloud)
        if noise is not None and noise > extent:
            # a noise level beyond the cloud's own extent makes any fit "at the noise"
            raise ValueError(f"noise {format_length(noise)} is larger than the cloud itself "
                             f"(its points {format_length(extent)} from their centroid, "
                             "RMS): the noise level is in the cloud's length unit (metres here; "
                             "the command line's --noise in --units)")
        check_loss(misfit_options.get("loss", "l2"), misfit_options.get("delta"),
                   misfit_options.get("trim", 0.1))
        if rigid is True if refine_pose is None else refine_pose:
            _check_pose_loss(misfit_options.get("loss", "l2"))
        T, r = self.align(cloud, rigid, **(icp_options or {}))
        t1 = time.perf_counter()
        estimated = noise is None and not cv
        sigma = 0.0 if cv else estimate_noise(cloud) if estimated else float(noise)
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"noise must be finite and >= 0, got {noise}")
        delta_h = self.discretisation_error(cloud) if sigma > 0 else 0.0
        sigma_eff = float(np.hypot(sigma, delta_h))
        # a robust loss's stop counts only the points it fits (`Misfit.fit_rms`): noise
        # alone leaves those nearer than sigma on average (0.79 sigma at a 10 % trim)
        fitted = fitted_noise_ratio(misfit_options.get("loss", "l2"),
                                    misfit_options.get("trim", 0.1),
                                    misfit_options.get("delta"), sigma_eff) if sigma > 0 else 1.0
        target = tau * fitted * sigma_eff
        rigid_rms = None
        if sigma > 0 and rigid_bound:
            # the rigid fit's residual bounds the noise floor from above: 6 parameters
            # fit m points, so E[RMS^2] >= sigma^2 (1 - 6/m); a registration that fits
            # worse than that has not yet reached the noise
            # (from the given pose, when there is one: an ICP from afar can end elsewhere)
            fit = r if r is not None else self.align(
                cloud, True, **{"init": T, **(icp_options or {})})[1]
            robust = (misfit_options.get("loss", "l2") != "l2"
                      or misfit_options.get("weights") is not None)
            # (with a robust loss the ICP's own inliers, as the stop counts only the fitted)
            rigid_rms = ((fit.rms if robust else fit.rms_all)
                         * np.sqrt(len(cloud) / max(len(cloud) - 6, 1)))
            target = min(target, rigid_rms)
        if refine_pose is None:
            refine_pose = rigid is True
        cv_rms = None
        t_cv = time.perf_counter()
        if cv:
            k_cv, cv_rms = self.cross_validate(cloud, T, refine_pose, folds, maxiter, gtol,
                                               bounds, **misfit_options)
        t2 = time.perf_counter()
        rf = self._functional(cloud, T, refine_pose, **misfit_options)
        misfit = rf.misfit
        rms_hist: list[float] = []
        lower = fitted * sigma_eff / tau  # below the noise band: closer can only fit noise
        white = ResidualWhiteness(cloud) if sigma > 0 and whiteness else None
        zs: list[float] = []
        band = {"fitted": fitted, "target": target, "lower": lower}
        trim = misfit_options.get("trim", 0.1)
        trimmed = sigma > 0 and misfit_options.get("loss") == "trimmed"

        def levels() -> None:
            """The band over the points a trimmed loss fits now: its trim leaves out the
            outliers first (beyond `OUTLIER_Z` sigma), noise's tails only with the rest
            (with a tenth of outliers and trim 0.1 the fitted noise is sigma itself)."""
            if not trimmed or misfit.last is None:
                return
            # (over the points the trim acts on: those the user gave a weight > 0)
            d = misfit.last["distances"][misfit.weights > 0]
            f = float(np.mean(d > OUTLIER_Z * sigma_eff)) if len(d) else 0.0
            k = fitted_noise_ratio("trimmed", max(trim - f, 0.0) / max(1.0 - f, 1e-12))
            top = tau * k * sigma_eff
            band.update(fitted=k, target=top if rigid_rms is None else min(top, rigid_rms),
                        lower=k * sigma_eff / tau)

        def stop(it) -> str | None:
            if refine_pose:  # the next line search's ICPs start from this iterate's pose
                rf.accept(rf.last_control)
            # from Phi = J at the iterate itself where it gives it, else from the last
            # evaluation (the iterate L-BFGS-B's line search just accepted)
            rms = misfit.rms_of(it.objective)
            # (robust losses and weights: over the points the loss fits, as the noise
            # level is estimated robustly)
            rms = misfit.fit_rms() if rms is None else rms
            rms_hist.append(float(rms))
            if cv:
                if it.iteration < k_cv:
                    return None
                return (f"cross-validation: iteration {k_cv} of {maxiter} predicts held-out "
                        f"points best ({folds} spatial folds: held-out RMS distance "
                        f"{cv_rms[k_cv] * 1e3:.3g} mm, {cv_rms[0] * 1e3:.3g} mm at the start)")
            levels()
            fitted, target, lower = band["fitted"], band["target"], band["lower"]
            if sigma <= 0 or rms > target:
                return None
            level = (f"{tau:g} x {sigma_eff * 1e3:.3g} mm"
                     + (f" x {fitted:.3g} (the points the loss fits)" if fitted != 1.0 else "")
                     + f" (noise {sigma * 1e3:.3g} mm" + (" estimated" if estimated else "")
                     + f", surface discretisation {delta_h * 1e3:.2g} mm)")
            if white is None:
                # (a rigid fit is made for this bound with any pose, given or not)
                bound = (f"a rigid fit's {rigid_rms * 1e3:.3g} mm (the noise's bound) <= "
                         if rigid_rms is not None
                         and rigid_rms <= tau * fitted * sigma_eff else "")
                return (f"discrepancy principle: RMS distance {rms * 1e3:.3g} mm <= {bound}"
                        + level)
            if rms <= lower:
                return (f"discrepancy principle: RMS distance {rms * 1e3:.3g} mm <= the noise "
                        f"band's lower edge {lower * 1e3:.3g} mm")
            z = white.z(rf.residuals(rf.last_control))
            zs.append(z)
            if z <= whiteness_z:
                return (f"discrepancy principle: RMS distance {rms * 1e3:.3g} mm in the noise "
                        f"band ({target * 1e3:.3g} mm at most: {level}) and white residuals "
                        f"(Moran z {z:.2f} <= {whiteness_z:g})")
            return None

        res = minimize(rf, bounds=bounds, gtol=gtol, maxiter=maxiter, callback=stop)
        if refine_pose and res.iterations > 0:
            T = rf.pose_of(res.control)
        elif refine_pose:
            # stopped at its start, the elastic stage made no step: the answer is the
            # rigid stage's, not the untrimmed refit of it that evaluated Phi there; its
            # misfit and RMS distance are said at that pose too
            at_T = rf.misfit  # (its cloud moved to that pose; checked already)
            at_T.set_points(apply_transform(invert(T), cloud), at_T.weights, check=False)
            j, _ = at_T.surface_value_and_gradient(np.zeros((len(at_T.nodes), 3)))
            r0, _ = self.control.regularisation(rf.regularisation, res.control)
            res.misfit, res.objective = j, j + r0
            if res.history:
                res.history[0] = replace(res.history[0], objective=j + r0)
            rms = at_T.rms_of(j)  # (as the path's: over the points the loss fits)
            rms_hist[:1] = [at_T.fit_rms() if rms is None else rms]
        t3 = time.perf_counter()
        return self._result(
            "optimal-control", T, r, res.displacement, noise=None if cv else sigma,
            noise_estimated=estimated, discrepancy=None if cv else band["target"],
            whiteness=zs,
            cross_validation=cv_rms,
            rms_history=rms_hist, reason=res.reason, control=res.control,
            nodal_forces=res.nodal_forces, force=res.force, iterations=res.iterations,
            time=t3 - t0, registration=res,
            timings={"rigid": t1 - t0, "noise": t_cv - t1, "cross_validation": t2 - t_cv,
                     "elastic": t3 - t2})

    def _functional(self, cloud, T, refine_pose, **misfit_options) -> SparseFunctional:
        """The elastic stage's functional for a cloud (cloud frame), from pose T."""
        misfit = Misfit(self.body, apply_transform(invert(T), cloud), **misfit_options)
        # the precomputed response, when there is one, is shared by every cloud's functional
        share = {"share": self._operator} if self._operator is not None else {
            "reduced_operator": False}
        if refine_pose:
            return PoseProjectedFunctional(self.model, self.control, misfit, cloud, T, **share)
        return SparseFunctional(self.model, self.control, misfit, pose=T, **share)

    def cross_validate(self, cloud, T=None, refine_pose: bool = False, folds: int = CV_FOLDS,
                       maxiter: int = MAX_ITERATIONS, gtol: float = 1e-6, bounds=None,
                       threads: int | None = None, **misfit_options) -> tuple[int, np.ndarray]:
        """The iteration count of the elastic stage that best predicts unseen points.

        K-fold cross-validation over compact patches of the cloud (`spatial_folds`):
        the elastic stage is run on the cloud less each patch, from pose T (refitted
        along the way when ``refine_pose``), for ``maxiter`` iterations, and the
        held-out patch's squared distances to the surface are summed at every
        iterate. The count with the least total is the one whose registration
        predicts data it was not fitted to best; an iteration's worth of fitting
        beyond it fits what the held-out patches say is not the organ (noise, or
        the faceted model's own error), with no noise level needed. Patches, not
        random points: a random point's neighbours are fitted, so it rewards
        fitting the surface locally; a patch asks the model to extrapolate, as it
        must to the targets inside the organ.

        The held-out points are scored with the fit's own loss and weights (a
        trimmed loss trims each held-out patch alike, Huber's is applied to it).
        With ``refine_pose`` each fold's pose is refitted to its own points, at
        count 0 too (where `register` returns the rigid stage's pose).

        Args:
            cloud: (m, 3) points, cloud frame.
            T: 4x4 pose model -> cloud (identity: aligned).
            refine_pose, maxiter, gtol, bounds, misfit_options: as for `register`.
            threads: how many folds run at once on the precomputed response in a
                serial process (default: one per available core, `available_cores`);
                under MPI or with direct solves they run one after another. The
                answer does not depend on it.

        Returns:
            (k, rms): the chosen iteration count and the held-out RMS distance per
            iteration (m; for the Huber loss sqrt(2 rho)), ``maxiter + 1`` values (a
            run that stops early keeps its answer for the remaining counts).
        """
        cloud = on_root(self.body.comm, load_points, cloud)
        _check_folds(len(cloud), folds)
        folds = int(folds)
        if threads is None:
            threads = available_cores()
        if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
            raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
        threads = min(int(threads), folds)
        T = np.eye(4) if T is None else as_transform(T)
        options = dict(misfit_options)
        w = point_weights(options.pop("weights", None), len(cloud))
        labels = spatial_folds(cloud, folds)
        sizes = np.bincount(labels, minlength=folds)
        if sizes.min() < CV_MIN_POINTS:
            raise ValueError(f"a spatial fold of the cloud holds {sizes.min()} points, fewer "
                             f"than {CV_MIN_POINTS}: points far from the rest (stray ones: "
                             "remove them) make folds of their own; or use fewer folds")
        for k in range(folds):
            if not np.any(w[labels != k]) or not np.any(w[labels == k]):
                raise ValueError(f"fold {k} has no weighted point to fit or to hold out")
        total = np.zeros(int(maxiter) + 1)

        def held_out_path(k: int) -> list[float]:
            held, wh = cloud[labels == k], w[labels == k]
            rf = self._functional(cloud[labels != k], T, refine_pose, weights=w[labels != k],
                                  **options)
            # each iterate with the held-out patch in its pose; on a precomputed
            # response the patch is scored after the run (`squared_distances_along`:
            # one product for the whole path), else at once, from the iterate's state
            # (after the run it would have to be solved again)
            iterates: list[np.ndarray] = []
            seen: list[np.ndarray] = []
            scored: list[np.ndarray] = []

            def record(it):
                c = rf.last_control.copy()
                if refine_pose:
                    rf.accept(c)
                y = apply_transform(invert(rf.pose_of(c)), held)
                if rf.dense:
                    iterates.append(c)
                    seen.append(y)
                else:
                    scored.append(rf.squared_distances_along([c], [y])[0])

            # (the answers of the folds are not kept: their checks would only repeat the
            # full run's warnings, five times, and their displacement is not formed, so
            # that on a precomputed response they leave the model alone)
            minimize(rf, bounds=bounds, gtol=gtol, maxiter=maxiter, callback=record,
                     plausibility=False, bound_checks=False, displacement=False)
            if rf.dense:
                scored = rf.squared_distances_along(iterates[: len(total)], seen[: len(total)])
            return [_held_out_loss(d2, wh, rf.misfit) for d2 in scored[: len(total)]]

        # the folds are independent runs: on the precomputed response in one process
        # they run on threads at once (the products and queries release the GIL, and
        # each fold has its own functional); under MPI every rank takes part in each
        # fold's collectives in turn, and direct solves share the model's state
        if threads > 1 and self._operator is not None and self.body.comm.size == 1:
            with ThreadPoolExecutor(threads, thread_name_prefix="liverreg-fold") as pool:
                paths = list(pool.map(held_out_path, range(folds)))
        else:
            paths = [held_out_path(k) for k in range(folds)]
        for path in paths:
            total += np.concatenate([path, np.full(len(total) - len(path), path[-1])])
        rms = np.sqrt(total / w.sum())
        return int(np.argmin(rms)), rms

    # -- the fictive-spring baseline -----------------------------------------------
    def spring_baseline(self, cloud, stiffness: float, rigid=True,
                        max_iterations: int = SPRING_UPDATES, tol: float = SPRING_TOL,
                        icp_options: dict | None = None) -> SparseResult:
        """Non-rigid ICP with fictive springs on the same model and fixed zone.

        Args:
            cloud: (m, 3) observed points (cloud frame).
            stiffness: spring stiffness per cloud point (N/m).
            rigid: as in `register`.
            max_iterations: bound on the closest-point updates.
            tol: stop when no surface node moves by more than ``tol`` times the
                largest displacement in an update.
        """
        if not self.material.is_linear:
            raise ValueError("the spring baseline is implemented for a linear material")
        if not stiffness > 0:
            raise ValueError(f"the spring stiffness must be > 0, got {stiffness}")
        t0 = time.perf_counter()
        cloud = on_root(self.body.comm, load_points, cloud)
        T, r = self.align(cloud, rigid, **(icp_options or {}))
        t1 = time.perf_counter()
        y = apply_transform(invert(T), cloud)
        body, model = self.body, self.model
        nodes, tris = self.surface_nodes, self.surface_triangles
        X0 = body.input_points[nodes]
        fixed = np.isin(nodes, body.zones["fixed"].nodes)
        g_of_input = np.empty(body.n_input, dtype=np.int64)  # input node -> global block dof
        g_of_input[body.global_input()] = np.arange(len(body.global_input()))
        u = np.zeros((body.n_input, 3))
        K = self._stiffness()
        A = K.duplicate(copy=True)  # K with the fixed rows; the springs are added to it
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
        ksp = self._spring_solver(A)
        b, x = A.createVecRight(), A.createVecRight()
        x.set(0.0)
        width = int(g_of_input.max()) + 1
        hist, it = [], 0
        reason = (f"the update limit ({max_iterations} closest-point updates) was reached "
                  "before the surface stopped moving: not converged")
        for it in range(1, max_iterations + 1):  # noqa: B007 - the count is returned
            Xs = np.ascontiguousarray(X0 + u[nodes])
            d2, tri, proj = igl.point_mesh_squared_distance(y, Xs, tris)
            hist.append(float(np.sqrt(np.mean(d2))))
            f = tris[tri]
            lam = _barycentric(proj, Xs[f[:, 0]], Xs[f[:, 1]], Xs[f[:, 2]])
            # springs k/2 |sum_a lam_a (X0_a + u_a) - y|^2, u = 0 on the fixed nodes:
            # stiffness k lam_a lam_b and load k lam_a (y - sum_b lam_b X0_b) for the free
            # a, b (the gap over every corner: a fixed one's position still counts)
            gap = y - np.einsum("ij,ijk->ik", lam, X0[f])
            lam[fixed[f]] = 0.0  # a fixed node takes no spring
            rhs = np.zeros((len(nodes), 3))
            for a in range(3):
                np.add.at(rhs, f[:, a], stiffness * lam[:, a:a + 1] * gap)
            K.copy(A, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            if body.comm.rank == 0:
                # the springs' stiffness, summed per (row, column) pair into CSR rows of
                # global dofs: the nodes of a triangle share a tetrahedron, so no new
                # nonzero appears in K's pattern
                ii = np.repeat(f, 3, axis=1).ravel()
                jj = np.tile(f, (1, 3)).ravel()
                vv = stiffness * (lam[:, :, None] * lam[:, None, :]).ravel()
                keep = vv != 0
                gi, gj = g_of_input[nodes[ii[keep]]], g_of_input[nodes[jj[keep]]]
                uniq, inv = np.unique(gi * width + gj, return_inverse=True)
                vals = np.bincount(inv, weights=vv[keep])
                ri, rj = uniq // width, uniq % width
                rows = (3 * ri[:, None] + np.arange(3)).ravel()  # one entry per component
                cols = (3 * rj[:, None] + np.arange(3)).ravel()
                vals = np.repeat(vals, 3)
                order = np.lexsort((cols, rows))
                rows, cols, vals = rows[order], cols[order], vals[order]
                rmap, start = np.unique(rows, return_index=True)
                indptr = np.append(start, len(rows)).astype(PETSc.IntType)
                A.setValuesIJV(indptr, cols.astype(PETSc.IntType), vals,
                               addv=PETSc.InsertMode.ADD_VALUES,
                               rowmap=rmap.astype(PETSc.IntType))
            A.assemble()
            load = np.zeros((body.n_input, 3))
            load[nodes] = rhs
            owned = body.from_input_order(load)[: body.n_owned].ravel()
            b.array[:] = np.where(model.free, owned, 0.0)
            ksp.setOperators(A)  # same pattern: a numeric refactorisation only
            ksp.solve(b, x)
            if ksp.getConvergedReason() < 0:
                raise RuntimeError(f"the spring system solve failed ({ksp.getConvergedReason()})")
            u_new = body.to_input_order(x.array.reshape(-1, 3))
            move = np.abs(u_new[nodes] - u[nodes]).max()
            u = u_new
            if move <= tol * max(np.abs(u[nodes]).max(), 1e-300):
                reason = SPRINGS_CONVERGED
                break
        Xs = np.ascontiguousarray(X0 + u[nodes])
        d2, tri, proj = igl.point_mesh_squared_distance(y, Xs, tris)
        hist.append(float(np.sqrt(np.mean(d2))))
        for v in (b, x, A):
            v.destroy()
        t2 = time.perf_counter()
        # what the springs pull with at the end, spread on the nodes
        f = tris[tri]
        lam = _barycentric(proj, Xs[f[:, 0]], Xs[f[:, 1]], Xs[f[:, 2]])
        lam[fixed[f]] = 0.0
        pull = np.zeros((len(nodes), 3))
        for a in range(3):
            np.add.at(pull, f[:, a], stiffness * lam[:, a:a + 1] * (y - proj))
        forces = np.zeros((body.n_input, 3))
        forces[nodes] = pull
        return self._result("springs", T, r, u, rms_history=hist, reason=reason,
                            iterations=it, time=t2 - t0, nodal_forces=forces,
                            force=forces.sum(axis=0),
                            timings={"rigid": t1 - t0, "elastic": t2 - t1})

    def tune_springs(self, cases, rigid=True, grid=None, max_iterations: int = SPRING_UPDATES,
                     tol: float = SPRING_TOL, extend: int = 3, callback=None
                     ) -> tuple[float, dict[float, float]]:
        """The spring stiffness with the least mean target error over cases of known truth.

        The baseline's one parameter, chosen as the benchmark does: once, on
        cases other than those it is compared on (`liverreg.synthetic` makes them).

        Args:
            cases: objects with ``cloud``, ``targets`` and ``targets_true`` (as
                `liverreg.synthetic.SparseCase`), in metres.
            rigid: as in `spring_baseline`.
            grid: the stiffnesses tried (N/m per cloud point, increasing, a geometric
                grid); default `spring_grid` for this material at the cases' spacing.
            extend: while the best is at an end of what was tried, try up to this many
                more beyond it, at the grid's ratio (a best at the edge of the grid is
                not known to be the best).
            callback: called with no argument after each baseline run (progress).

        Returns:
            The best stiffness, and the mean target error (m) of each one tried.
        """
        cases = list(cases)
        if not cases:
            raise ValueError("tune_springs needs at least one case")
        if grid is None:
            grid = spring_grid(self.material.E, point_spacing(cases[0].cloud))
        grid = [float(k) for k in grid]
        if not grid or any(not (np.isfinite(k) and k > 0) for k in grid) or any(
                b <= a for a, b in zip(grid[:-1], grid[1:], strict=True)):
            raise ValueError(f"the grid must be increasing positive stiffnesses, got {grid}")
        interps = [TargetInterpolator(self.body, c.targets) for c in cases]
        scores: dict[float, float] = {}

        def score(k: float) -> None:
            errors = []
            for c, ti in zip(cases, interps, strict=True):
                r = self.spring_baseline(c.cloud, k, rigid=rigid, max_iterations=max_iterations,
                                         tol=tol)
                errors.append(tre(r.map(ti), c.targets_true).mean)
                if callback is not None:
                    callback()
            scores[k] = float(np.mean(errors))

        for k in grid:
            score(k)
        best = min(scores, key=scores.get)
        if len(grid) > 1:  # (a single stiffness is a choice, not a search)
            ratio = grid[-1] / grid[-2]
            for _ in range(int(extend)):
                if min(scores) < best < max(scores):
                    break
                score(best * ratio if best == max(scores) else best / ratio)
                best = min(scores, key=scores.get)
            if not min(scores) < best < max(scores):
                log.warning("the spring stiffness with the least target error, %.3g N/m per "
                            "point, is at an end of those tried (%.3g to %.3g): the best may "
                            "lie beyond", best, min(scores), max(scores))
        return best, dict(sorted(scores.items()))

    def _stiffness(self) -> PETSc.Mat:
        """The model's stiffness matrix K with its fixed rows (`ForwardModel.stiffness`),
        assembled once."""
        if self._K is None:
            self._K = self.model.stiffness()
            self._K.setOption(PETSc.Mat.Option.SPD, True)
            self._held.append(self._K)
        return self._K

    def _spring_solver(self, A):
        if self._spring_ksp is None:
            prefix = self.model.prefix + "springs_"
            _set_options(prefix, LINEAR_SOLVER)
            ksp = PETSc.KSP().create(self.body.comm)
            ksp.setOptionsPrefix(prefix)
            ksp.setOperators(A)
            ksp.setFromOptions()
            self._spring_ksp = ksp
            self._held.insert(0, ksp)  # (destroyed before the matrices it uses)
        return self._spring_ksp


def point_spacing(cloud: np.ndarray, k: int = SPACING_NEIGHBOURS) -> float:
    """The spacing 1 / sqrt(rho) of a cloud's points on the surface, rho the points per
    unit area: rho = (k - 1/3) / (pi median(r_k^2)), r_k the distance of a point to its
    k-th nearest other point, whose pi rho r_k^2 is Gamma(k)-distributed, of median
    about k - 1/3, for points drawn uniformly by area; about 10 % low on a square
    grid; exact duplicates counted once. The points near a patch's border see fewer
    neighbours: measured on uniform points in a square, the estimate is 1.26 times the
    spacing for 20 points, 1.08 for 100, 1.04 for 300, 1.02 for 1000 (a cloud's few
    hundred: within a few per cent).

    Raises:
        ValueError: fewer than k + 1 distinct points.
    """
    cloud = np.unique(np.asarray(cloud, dtype=float), axis=0)
    if len(cloud) < k + 1:
        raise ValueError(f"the spacing of a cloud needs at least {k + 1} distinct points, "
                         f"got {len(cloud)}")
    r = cKDTree(cloud).query(cloud, k=k + 1)[0][:, k]
    return float(np.sqrt(np.pi * np.median(r**2) / (k - 1.0 / 3.0)))


def spring_grid(young: float, spacing: float) -> tuple[float, ...]:
    """`SPRING_GRID` for a material of Young's modulus ``young`` (Pa) and clouds of that
    point spacing (m): a spring per point of area spacing^2 is a stiffness per area,
    which scales with the tissue's E / length; the grid is the benchmark's at E 20 kPa
    and 5 mm."""
    scale = (young / SPRING_REFERENCE[0]) * (spacing / SPRING_REFERENCE[1])
    return tuple(scale * k for k in SPRING_GRID)


def _destroy(objects: list) -> None:
    for o in objects:
        o.destroy()
    objects.clear()


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system tells)."""
    if hasattr(os, "sched_getaffinity"):
        return max(len(os.sched_getaffinity(0)), 1)
    return os.cpu_count() or 1


def _held_out_loss(d2: np.ndarray, w: np.ndarray, misfit: Misfit) -> float:
    """Twice the misfit's loss of held-out points (their squared distances d2 and
    weights w), summed: the squared distances themselves for the l2 loss."""
    w, rho, _, _ = misfit.loss_terms(np.sqrt(np.maximum(d2, 0.0)), w)
    return float(2.0 * (w @ rho))


def _check_folds(m: int, folds) -> None:
    if isinstance(folds, bool) or not isinstance(folds, numbers.Integral) or folds < 2:
        raise ValueError(f"folds must be an integer >= 2, got {folds!r}")
    if m < folds * CV_MIN_POINTS:
        raise ValueError(f"cross-validation over {folds} folds needs at least "
                         f"{folds * CV_MIN_POINTS} points ({CV_MIN_POINTS} per fold); the "
                         f"cloud has {m}")


def _barycentric(p, a, b, c) -> np.ndarray:
    from .misfit import _barycentric as bary

    return bary(p, a, b, c)


__all__ = ["MAX_ITERATIONS", "TAU", "WHITENESS_Z", "PoseProjectedFunctional",
           "ResidualWhiteness", "SparseFunctional", "SparseRegistration",
           "SPRING_GRID", "SparseResult", "available_cores", "estimate_noise",
           "fitted_noise_ratio", "point_spacing", "seen_thickness", "spatial_folds",
           "spring_grid", "view_zones"]
