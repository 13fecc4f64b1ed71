"""The data misfit: distance of the observed points to the deformed matching surface.

J(u) = 1/m sum_j w_j rho(|p_u(y_j) - y_j|), rho(r) = r^2/2 by default, with p_u(y)
the exact closest point of the deformed matching surface (point-triangle
projection by libigl's AABB tree, in C++). Its derivative with respect to the
surface nodes is, by Danskin's theorem, (p_j - y_j) w_j rho'(r_j)/r_j / m spread
onto the nodes of the triangle hit with the barycentric weights of p_j: a
projection on an edge or a vertex has zero weight on the other nodes, so the
triangle libigl picks there does not matter.

Speed: building libigl's tree on the whole surface at every evaluation costs
more than everything else of a linear evaluation. The query is therefore run on
the triangles near the cloud only, chosen at an *anchor* state X_a: those whose
ball about the centroid (centre c_T, radius r_T at X_a) comes within R of a cloud
point. Any point of a triangle left out lies, at a state X, within r_T + delta of
c_T, delta = max_nodes |X - X_a|, so it is farther than R - delta from every cloud
point. The subset's answer is therefore exact whenever every point's distance is
at most R - delta; when that check fails the subset is chosen anew at X (with a
larger R if needed). Nothing is approximate: the result is that of the full tree.
A new cloud (the next frame) keeps the subset: a new point within e_j of the
anchor's cloud is farther than R - e_j - delta from every left-out triangle, and
the check is made point by point with that room. A subset is chosen with room for
the next cloud to differ from the current one as much as the last one did, and for
the state to move about as far as the points were off at the last cloud's best
state (not at an optimiser's far trials). When the subset would be the whole
surface (a state far from the cloud), the whole surface is kept as the subset, with
its tree, until the next cloud: nothing is left out, so it needs no check.

The subset's own tree is not rebuilt at every state either: it is built with each
triangle's box grown by rho (`TREE_MARGIN` of the mesh size) and queried with the
triangles' current corners, which its boxes still bound until a node has moved by
rho; libigl uses the boxes only to prune and the true corners at the leaves.
For a surface that moves linearly with a control (a linear model,
`linear_value_and_gradient`), only the subset's rows of the response are
multiplied at each evaluation; the other nodes' motion is bounded by the norms of
their rows times the control's change.

In parallel every rank holds the whole deformed matching surface (gathered, it
is small) and returns the derivative on the dofs it owns.
"""

from __future__ import annotations

import copy
import os
import threading

import igl
import numpy as np
from mpi4py import MPI
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from ._mpi import on_root
from .checks import body_size, check_cloud, mean_edge, triangle_reach
from .mesh import Body
from .pointcloud import Cloud, read_cloud

LOSSES = ("l2", "huber", "trimmed")
#: the near subset's tree has its boxes grown by this fraction of the mean triangle
#: radius: it is rebuilt only when a node has moved that much (a fraction of the mesh
#: size, whatever the units) since it was built
TREE_MARGIN = 0.25


def _moved(X: np.ndarray, Xa: np.ndarray) -> float:
    """How far a node has moved from Xa to X, at most."""
    d = X - Xa
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d))))


def _proven(near, hit, delta: float) -> bool:
    """Whether a subset answer is that of the whole surface: each point j is within
    R - e_j - delta of the subset, so no left-out triangle (farther than R from
    every point of the anchor's cloud, of which j is within e_j, and moved by at
    most delta since) can be closer."""
    if hit is None or delta >= near.R:
        return False
    room = near.R - delta - near.slack
    return bool(np.all(room > 0) and np.all(hit[-1] <= room * room))


def _proven_linear(near, hit, c: np.ndarray) -> bool:
    """`_proven` for a linear surface at control c: each left-out triangle, at least
    ``clearance`` from the anchor's cloud there, has moved since by at most its
    motion at the base control plus its nodes' gain times |c - base|."""
    if hit is None:
        return False
    if len(near.clearance) == 0:
        return True
    need = float(np.max(np.sqrt(hit[-1]) + near.slack))
    step = float(np.linalg.norm(c - near.base_c))
    return bool(np.min(near.clearance - near.base_moves - near.moves * step) > need)


class LinearSurface:
    """A matching surface whose displacement is linear in a vector c: u = u0 + S c.

    Args:
        u0: (n_match, 3) displacement of the matching nodes at c = 0.
        S: (3 n_match, k) response of their displacement (node-major) to c.

    Attributes:
        gain: (n_match,) the norm of each node's 3 x k block of S, so that a node
            moves by at most gain |dc| when c changes by dc.
    """

    def __init__(self, u0: np.ndarray, S: np.ndarray):
        self.u0 = np.ascontiguousarray(u0, dtype=float)
        self.S = np.ascontiguousarray(S, dtype=float)
        if self.S.ndim != 2 or self.S.shape[0] != 3 * len(self.u0):
            raise ValueError(f"S must be (3 n, k) with n = {len(self.u0)}, got {self.S.shape}")
        if not (np.all(np.isfinite(self.u0)) and np.all(np.isfinite(self.S))):
            raise ValueError("the linear surface's displacement is not finite (u0 or S)")
        blocks = self.S.reshape(len(self.u0), 3, -1)
        G = np.einsum("nik,njk->nij", blocks, blocks)
        self.gain = np.sqrt(np.maximum(np.linalg.eigvalsh(G)[:, -1], 0.0))
        self._kept = threading.local()  # the last answer, one per thread

    def displacement(self, c: np.ndarray) -> np.ndarray:
        """u0 + S c as (n_match, 3), read-only.

        The last answer is kept (one per thread: functionals on threads share the
        surface): a pose-projected evaluation forms the whole surface for its ICP, and
        the misfit's proof may need it again at the same control.
        """
        c = np.asarray(c, dtype=float)
        key = c.tobytes()
        last = getattr(self._kept, "last", None)
        if last is not None and last[0] == key:
            return last[1]
        u = self.u0 + (self.S @ c).reshape(-1, 3)
        u.flags.writeable = False
        self._kept.last = (key, u)
        return u


def point_weights(weights, m: int) -> np.ndarray:
    """Per-point weights of a cloud of m points as an array (ones when None).

    Raises:
        ValueError: unless m finite values >= 0, not all zero.
    """
    if weights is None:
        return np.ones(m)
    w = np.array(weights, dtype=float).ravel()  # (a copy: see `read_cloud`)
    if w.shape != (m,) or np.any(w < 0) or not w.any() or not np.all(np.isfinite(w)):
        raise ValueError(f"weights must be {m} finite values >= 0, not all zero")
    return w


def check_loss(loss: str, delta: float | None = None, trim: float = 0.1) -> None:
    """Refuse a loss `Misfit` cannot use (ValueError), before any work is done."""
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if loss == "huber" and not (delta is not None and np.isfinite(delta) and delta > 0):
        raise ValueError("the huber loss needs a threshold delta > 0 (metres)")
    if loss == "trimmed" and not 0 <= trim < 1:
        raise ValueError(f"trim must be in [0, 1), got {trim}")


def _finite(X: np.ndarray) -> np.ndarray:
    """X, refused unless finite: a surface with no closest points."""
    if not np.all(np.isfinite(X)):
        raise ValueError("the matching surface's displacement is not finite")
    return X


def _balls(X: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle's centroid and radius (centroid to farthest corner) at X."""
    corners = X[triangles]
    centre = corners.mean(axis=1)
    d = corners - centre[:, None]
    return centre, np.sqrt(np.max(np.einsum("ijk,ijk->ij", d, d), axis=1))


def _room(farthest: float, rbar: float) -> float:
    """The radius a subset is chosen with: room for the state to move about as far as
    the points are off now (a failed proof only costs a new choice)."""
    return 2.0 * farthest + 0.25 * rbar


class _Near:
    """The triangles near the cloud, chosen at an anchor state, with their tree.

    Args:
        X: (n, 3) the matching nodes at the anchor; R: the radius of the choice.
        subset: indices of the chosen triangles; triangles: all of them.
        rbar: the triangles' mean radius at the anchor (the tree's boxes are grown
            by `TREE_MARGIN` of it).
        cloud_tree: the k-d tree of the cloud the subset was chosen for.
        clearance: how far each left-out triangle was from that cloud at least.
        surface, c: the linear surface and its control at the anchor, if any.
    """

    def __init__(self, X, R, subset, triangles, rbar, cloud_tree, clearance,
                 surface=None, c=None):
        self.Xa, self.R, self.subset, self.rbar = X.copy(), R, subset, rbar
        self.rho = TREE_MARGIN * rbar
        self.cloud_tree, self.clearance = cloud_tree, clearance
        self.slack = np.zeros(cloud_tree.n)  # each point's distance to that cloud
        tris = triangles[subset]
        self.nodes = np.unique(tris)
        # corners as indices into nodes: the tree's element i is the triangle local[i]
        self.local = np.ascontiguousarray(np.searchsorted(self.nodes, tris), dtype=np.int64)
        k = len(subset)  # the stand-ins' corners: all low corners, all high, all centres
        self.E_boxes = np.arange(3 * k, dtype=np.int64).reshape(3, k).T.copy()
        self.corner = [np.ascontiguousarray(self.local[:, i]) for i in range(3)]
        self.tree, self.tree_X = None, None
        self.surface = surface
        if surface is not None:
            left = np.ones(len(triangles), dtype=bool)
            left[subset] = False
            self.left = triangles[left]
            self._follow(surface, c, X)

    def _follow(self, surface: LinearSurface, c: np.ndarray, X: np.ndarray) -> None:
        """Take a linear surface, at control c where its nodes are at X (the anchor's
        subset and clearances are kept: they bound any state by its motion since)."""
        k = surface.S.shape[1]
        self.surface, self.c = surface, np.array(c, dtype=float)
        self.rows = np.ascontiguousarray(
            surface.S.reshape(len(X), 3, k)[self.nodes].reshape(-1, k))
        # the nodes' positions less their linear part: Xs = Xs0 + rows c
        self.Xs0 = X[self.nodes] - (self.rows @ self.c).reshape(-1, 3)
        self.moves = surface.gain[self.left].max(axis=1)  # per unit of |dc|
        # the left-out triangles' motion since the anchor is bounded from a base control
        self.base_c, self.base_moves = self.c, self._moved_left(X)

    def _moved_left(self, X: np.ndarray) -> np.ndarray:
        """How far each left-out triangle's nodes have moved from the anchor to X."""
        moved = np.sqrt(np.einsum("ij,ij->i", X - self.Xa, X - self.Xa))
        return moved[self.left].max(axis=1) if len(self.left) else np.zeros(0)

    def followed(self, surface: LinearSurface, c: np.ndarray, X: np.ndarray) -> _Near:
        """This subset for another linear surface (a copy; its tree is shared)."""
        out = copy.copy(self)
        out._follow(surface, c, X)
        return out

    def build_tree(self, Xs: np.ndarray) -> None:
        """libigl's tree on the subset at Xs, each triangle's box grown by rho.

        The tree is given, for each triangle, the grown box's two corners and its
        centre as a stand-in triangle, and queried with the true corners: its
        boxes bound every triangle that moved by less than rho in each coordinate
        since, so its pruning, and so its answer, is exact until then.
        """
        a, b, c = (Xs[i] for i in self.corner)
        k = len(a)
        boxes = np.empty((3 * k, 3))  # written in place: about 6 times faster than
        lo, hi, centre = boxes[:k], boxes[k:2 * k], boxes[2 * k:]  # reducing (k, 3, 3)
        np.minimum(np.minimum(a, b, out=lo), c, out=lo)
        lo -= self.rho
        np.maximum(np.maximum(a, b, out=hi), c, out=hi)
        hi += self.rho
        np.add(a, b, out=centre)
        centre += c
        centre /= 3.0
        self.tree = igl.AABB()
        self.tree.init(boxes, self.E_boxes)
        self.tree_X = Xs.copy()


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (k, 3) of points p in triangles (a, b, c)."""
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    l1 = (d11 * d20 - d01 * d21) / den
    l2 = (d00 * d21 - d01 * d20) / den
    return np.column_stack([1 - l1 - l2, l1, l2])


def load_points(points) -> np.ndarray:
    """An (m, 3) float array from an array or a point-cloud file (`liverreg.pointcloud`).

    Raises:
        CloudError (a ValueError): on a malformed cloud; its FileNotFoundError
            subclass when the file does not exist.
    """
    return read_cloud(points)


class Misfit:
    """Closest-point misfit of a point cloud to the deformed matching zone.

    Args:
        body: the body; needs a ``matching`` zone with triangles.
        points: (m, 3) observed points (metres), or a file of them; rank 0's are used.
        weights: optional per-point weights (m,), >= 0, not all zero.
        loss: ``"l2"`` (default), ``"huber"`` (quadratic up to ``delta``, then
            linear: outliers pull with a bounded force) or ``"trimmed"`` (the
            fraction ``trim`` of points farthest from the surface is ignored at
            each evaluation).
        delta: Huber threshold (metres), required for ``"huber"``.
        trim: fraction in [0, 1) of points dropped by ``"trimmed"``.
        name: the cloud's name in messages (a file's path by default).
    """

    def __init__(self, body: Body, points: Cloud, weights: ArrayLike | None = None,
                 loss: str = "l2",
                 delta: float | None = None, trim: float = 0.1, name: str | None = None):
        if "matching" not in body.zones or len(body.zones["matching"].triangles) == 0:
            raise ValueError("the body has no matching zone with triangles")
        check_loss(loss, delta, trim)
        self.body, self.loss, self.delta, self.trim = body, loss, delta, trim
        zone = body.zones["matching"]
        self.nodes = np.unique(zone.triangles)  # the surface; isolated zone nodes play no part
        self.triangles = np.ascontiguousarray(
            np.searchsorted(self.nodes, zone.triangles).astype(np.int64))
        self.reference = body.input_points[self.nodes]
        self._pos, self._dofs = body.owned_dofs(self.nodes)
        self._serial = body.comm.size == 1
        #: counts of closest-point queries on the near subset, of subset (re)choices,
        #: of builds of the subset's tree, and of the points this rank queried
        self.queries = {"subset": 0, "anchor": 0, "tree": 0, "points": 0}
        self._radius = None  # first radius tried when a subset is chosen
        # how far the last new cloud's points were from the previous one's, at most: a
        # subset is chosen with that much room, so that it can serve the next cloud
        self._shift = 0.0
        self._near = None
        # the largest distance of a point at the best state seen with this cloud (the
        # lowest value: an optimiser's answer, where the next cloud starts), with its value
        self._farthest, self._best = 0.0, np.inf
        self._node_tree = cKDTree(self.reference)
        self._rest_tree = None  # libigl's tree of the undeformed surface (`rest_value`)
        self._reach = triangle_reach(self.reference, self.triangles)
        # the triangles' mean radius in the reference state
        self._rbar = float(_balls(self.reference, self.triangles)[1].mean())
        self._size = body_size(body.input_points)
        #: the matching triangles' mean edge (m): the model's own scale there
        self.edge = mean_edge(self.reference, self.triangles)
        self.set_points(points, weights, name=name)

    def set_points(self, points: Cloud, weights: ArrayLike | None = None, check: bool = True,
                   name: str | None = None) -> None:
        """Observe another cloud (e.g. the next camera frame), keeping the surface set-up.

        Args:
            points: (m, 3) observed points (metres), or a file of them; rank 0's are used.
            weights: optional per-point weights (m,), >= 0, not all zero.
            check: check the cloud against the reference surface (`check_cloud`:
                refuses a cloud far from it). False for the same cloud moved by an
                optimiser (a pose fitted to a deformed surface may lie far from the
                undeformed one); the warnings of the last check are kept.
            name: the cloud's name in messages (a file's path by default).
        """
        # rank 0's cloud, as create_body takes rank 0's mesh: ranks with clouds of their
        # own (an unseeded noise, another file) would mix their shares of them into one
        # answer, or hang with clouds of other sizes (in serial, a plain call)
        def read():
            p = load_points(points)
            return p, point_weights(weights, len(p))

        pts, w = on_root(self.body.comm, read)
        m = len(pts)
        #: warnings on the cloud (duplicated points); bad clouds raise `CloudError`
        if check or not hasattr(self, "warnings"):
            if name is None:
                name = str(points) if isinstance(points, (str, os.PathLike)) else (
                    "the point cloud")
            self.warnings = check_cloud(pts, self.reference, self.triangles,
                                        self.body.input_points, name=name,
                                        tree=self._node_tree,
                                        reach=self._reach, size=self._size, weights=w,
                                        loss=self.loss)
        self.points, self.weights = np.ascontiguousarray(pts), w
        near = self._near
        if near is not None:
            # the subset was chosen for the anchor's cloud: a new point within e of
            # one of those is farther than R - e from every left-out triangle
            e, _ = near.cloud_tree.query(self.points)
            near.slack = e
            self._shift = float(e.max())
            # the room the last cloud needed (its points' distances at its best
            # state, not at an optimiser's far trials): a subset more than twice as
            # wide as that costs more in queries than a new choice
            self._radius = _room(self._farthest, near.rbar)
            if near.R > 2.0 * (self._radius + self._shift):
                near = None
        self._farthest, self._best = 0.0, np.inf
        self._cloud_tree = cKDTree(self.points)
        # each rank queries a contiguous share of the points (see `_closest`)
        size, rank = self.body.comm.size, self.body.comm.rank
        counts = np.full(size, m // size) + (np.arange(size) < m % size)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._share = slice(int(starts[rank]), int(starts[rank] + counts[rank]))
        self._gather = (5 * counts, 5 * starts)
        self._near = near  # the triangles near the cloud, with their tree (chosen at first use)
        self.last = None  # details of the last evaluation, for diagnostics
        #: counts the clouds observed: a functional's cached values are this one's
        self.version = getattr(self, "version", -1) + 1

    def surface_displacement(self, u_local: np.ndarray) -> np.ndarray:
        """Displacement (n_match, 3) of the matching nodes, on every rank.

        Args:
            u_local: local block values of the displacement, (n_local, 3).
        """
        if self._serial:  # (every matching node is this rank's, in order)
            return u_local[self._dofs]
        return self.body.gather_rows(np.empty((len(self.nodes), 3)), self._pos,
                                     u_local[self._dofs])

    def surface_value_and_gradient(self, u_match: np.ndarray) -> tuple[float, np.ndarray]:
        """J and dJ/du on the matching nodes (n_match, 3), given their displacement.

        Raises:
            ValueError: on a displacement that is not finite (no closest point).
        """
        X = _finite(np.ascontiguousarray(self.reference + u_match))
        near, hit = self._near, None
        if near is not None:
            delta = _moved(X, near.Xa)
            if delta < near.R:
                hit = self._query(near, X[near.nodes])
                hit = hit if _proven(near, hit, delta) else None
        if hit is None:
            hit = self._choose(X)
        value, g, nodes = self._value_and_gradient(*hit[:5])
        if nodes is None:
            return value, g
        out = np.zeros_like(X)
        out[nodes] = g
        return value, out

    def linear_value_and_gradient(self, surface: LinearSurface,
                                  c: np.ndarray) -> tuple[float, np.ndarray]:
        """J and dJ/dc for a matching surface that moves linearly with c (u = u0 + S c).

        Only the rows of S of the nodes near the cloud are multiplied: the motion of
        each left-out triangle since the anchor is bounded by its motion at a base
        control plus ``surface.gain`` times the distance to it, and computed in full
        (the base then moves there) only when that bound is not enough for the proof.
        """
        near, hit = self._near, None
        X = None  # the whole surface at c: computed once, and only off the fast path

        def whole():
            return _finite(self.reference + surface.displacement(c))

        if near is not None and near.surface is not None and near.surface is not surface:
            # another linear surface (e.g. a linearisation at a new state): the subset,
            # chosen for this cloud, may still serve; the proof below says whether
            X = whole()
            near = self._near = near.followed(surface, c, X)
        if near is not None and near.surface is surface:
            hit = self._query(near, _finite(near.Xs0 + (near.rows @ c).reshape(-1, 3)))
            if not _proven_linear(near, hit, c):
                if X is None:
                    X = whole()
                near.base_c, near.base_moves = c.copy(), near._moved_left(X)
                hit = hit if _proven_linear(near, hit, c) else None
        if hit is None:
            if X is None:
                X = whole()
            hit = self._choose(np.ascontiguousarray(X), surface, c)
        value, g, nodes = self._value_and_gradient(*hit[:5])
        if nodes is None:
            return value, surface.S.T @ g.ravel()
        return value, self._near.rows.T @ g.ravel()

    def loss_terms(self, r: np.ndarray, weights: np.ndarray):
        """The loss of distances r: (weights after trimming, rho(r), rho'(r) / r, the
        count J divides by), so that J = sum(w rho) / m."""
        w = np.array(weights, dtype=float)
        m = len(r)
        if self.loss == "trimmed":
            w, m = _trimmed(r, w, self.trim)
        if self.loss == "huber":
            far = r > self.delta
            rho = np.where(far, self.delta * r - self.delta**2 / 2, r**2 / 2)
            scale = np.where(far, self.delta / np.maximum(r, 1e-300), 1.0)
        else:
            rho, scale = r**2 / 2, np.ones_like(r)
        return w, rho, scale, m

    def _value_and_gradient(self, tri, proj, f, Xn, nodes):
        """J and its derivative on the nodes Xn (their indices ``nodes``, None: all),
        given each point's closest triangle (global index), point and local corners."""
        y = self.points
        res = proj - y
        r = np.linalg.norm(res, axis=1)
        w, rho, scale, m = self.loss_terms(r, self.weights)
        value = float(w @ rho) / m
        if value <= self._best:
            self._farthest, self._best = float(r.max()), value
        lam = _barycentric(proj, Xn[f[:, 0]], Xn[f[:, 1]], Xn[f[:, 2]])
        coef = (w * scale / m)[:, None] * res
        contrib = (lam[:, :, None] * coef[:, None, :]).reshape(-1, 3)
        idx = f.ravel()
        grad = np.column_stack([np.bincount(idx, weights=contrib[:, d], minlength=len(Xn))
                                for d in range(3)])
        self.last = {"distances": r, "projections": proj, "triangles": tri, "weights": w,
                     "barycentric": lam}
        return value, grad, nodes

    def _query(self, near: _Near, Xs: np.ndarray):
        """Each point's closest triangle and point on the near subset, its nodes at Xs."""
        if near.tree is None or np.max(np.abs(Xs - near.tree_X)) > 0.999 * near.rho:
            # the tree's boxes, grown by rho, no longer hold the triangles
            near.build_tree(Xs)
            self.queries["tree"] += 1
        Xs = np.ascontiguousarray(Xs)
        sq, t, p = self._closest(lambda y: near.tree.squared_distance(Xs, near.local, y))
        self.queries["subset"] += 1
        return near.subset[t], p, near.local[t], Xs, near.nodes, sq

    def _closest(self, query):
        """``query(points) -> (squared distances, triangles, closest points)`` for the
        whole cloud. On several ranks each queries its share of the points and the
        answers are gathered: the same arrays on every rank as the serial query (the
        rest of an evaluation is repeated on each rank, which hold the same data)."""
        if self._serial:
            self.queries["points"] += len(self.points)
            return query(self.points)
        y = np.ascontiguousarray(self.points[self._share])
        mine = np.empty((len(y), 5))
        if len(y):  # (fewer points than ranks leaves some with none)
            sq, t, p = query(y)
            mine[:, 0], mine[:, 1], mine[:, 2:] = np.ravel(sq), np.ravel(t), p
        self.queries["points"] += len(y)
        whole = np.empty((len(self.points), 5))
        self.body.comm.Allgatherv(mine, [whole, *self._gather, MPI.DOUBLE])
        # triangle indices are exact in a double
        return whole[:, 0], whole[:, 1].astype(np.int64), np.ascontiguousarray(whole[:, 2:])

    def _choose(self, X: np.ndarray, surface: LinearSurface | None = None,
                c: np.ndarray | None = None):
        """Choose the near subset anew at X (anchor) and query it; the whole surface
        when the subset would be all of it."""
        self.queries["anchor"] += 1
        y, T = self.points, self.triangles
        centre, radius = _balls(X, T)
        R = (self._radius if self._radius is not None else float(radius.mean())) + self._shift
        lo, hi = y.min(axis=0), y.max(axis=0)
        while True:
            # triangles whose ball comes within R of a point: a box test first, then
            # the cloud's k-d tree on what is left
            reach = (R + radius)[:, None]
            cand = np.flatnonzero(np.all((centre >= lo - reach) & (centre <= hi + reach),
                                         axis=1))
            d, _ = self._cloud_tree.query(centre[cand], distance_upper_bound=R + radius.max())
            subset = cand[d <= R + radius[cand]]
            if len(subset) == 0:
                R *= 2.0
                continue
            if len(subset) == len(T):
                # the whole surface: kept as a subset with nothing left out (always
                # exact, R infinite) until the next cloud, so that the evaluations
                # after it keep its tree instead of choosing again and querying
                # without one (a far trial state of a frame made every later
                # evaluation of the cloud pay both); the tree's margin and the next
                # cloud's room from the triangles' size in the reference state, since
                # a far state may be a distorted one
                near = _Near(X, np.inf, np.arange(len(T)), T, self._rbar,
                             self._cloud_tree, np.zeros(0), surface, c)
                self._near = near
                return self._query(near, X[near.nodes])[:-1]
            # how far each left-out triangle was from the cloud at least (from its
            # centre: to the nearest point, or to the cloud's box), for the proof
            left = np.ones(len(T), dtype=bool)
            left[subset] = False
            gap = np.linalg.norm(np.maximum(np.maximum(lo - centre, centre - hi), 0.0), axis=1)
            far = np.maximum(gap, R + radius)
            far[cand] = np.maximum(far[cand], np.minimum(d, R + radius.max()))
            rbar = float(radius.mean())
            near = _Near(X, R, subset, T, rbar, self._cloud_tree, (far - radius)[left],
                         surface, c)
            hit = self._query(near, X[near.nodes])
            dmax = float(np.sqrt(hit[-1].max()))
            if _proven(near, hit, 0.0):
                self._radius = _room(dmax, rbar)  # for the next choice
                self._near = near
                return hit[:-1]
            R = max(2.0 * R, 2.0 * dmax)

    def value_and_gradient(self, u_local: np.ndarray) -> tuple[float, np.ndarray]:
        """J(u) and its derivative on the owned dofs (3 n_owned,).

        Args:
            u_local: local block values of the displacement, (n_local, 3).
        """
        value, g = self.surface_value_and_gradient(self.surface_displacement(u_local))
        out = np.zeros((self.body.n_owned, 3))
        out[self._dofs] = g[self._pos]
        return value, out.ravel()

    def rest_value(self, below: float | None = None) -> float:
        """J of the undeformed surface (zero displacement) for the current cloud, without
        a solve and without touching what the evaluations keep.

        Args:
            below: if given, a lower bound of J that reaches it is returned instead
                (from each point's distance to the nearest surface node less a
                triangle's reach): enough to tell J >= below without a closest-point
                query.
        """
        if below is not None:
            # a sixteenth of the points first: the l2 and Huber sums, nondecreasing in
            # every distance, over some points are lower bounds too (a sequence's warm
            # start is hundreds of times below)
            trimmed = self.loss == "trimmed"
            for part in (slice(None),) if trimmed else (slice(None, None, 16), slice(None)):
                d, _ = self._node_tree.query(self.points[part])
                r = np.maximum(d - self._reach, 0.0)
                if trimmed:
                    # the points the trim keeps change with the distances (with unequal
                    # weights J is then no monotone function of them), but each kept
                    # one weighs at least its bound: the smallest `keep` of those
                    w = self.weights
                    pos = w > 0
                    keep = _kept(np.count_nonzero(pos), self.trim)
                    bound = float(np.sort(w[pos] * r[pos] ** 2 / 2)[:keep].sum()) / keep
                else:
                    w, rho, _, _ = self.loss_terms(r, self.weights[part])
                    bound = float(w @ rho) / len(self.points)
                if bound >= below:
                    return bound
        if self._rest_tree is None:
            self._rest_tree = igl.AABB()
            self._rest_tree.init(self.reference, self.triangles)
        sq, _, _ = self._closest(lambda y: self._rest_tree.squared_distance(
            self.reference, self.triangles, np.ascontiguousarray(y)))
        r = np.sqrt(np.maximum(sq, 0.0))
        w, rho, _, m = self.loss_terms(r, self.weights)
        return float(w @ rho) / m

    def rms_of(self, value: float) -> float | None:
        """The RMS distance from J's value, when J is half the mean squared distance
        (the l2 loss with unit weights); None for other losses or weights."""
        if self.loss == "l2" and np.all(self.weights == 1.0):
            return float(np.sqrt(2.0 * value))
        return None

    def rms(self) -> float:
        """Root mean square distance of the points at the last evaluation (metres)."""
        if self.last is None:
            raise RuntimeError("no evaluation yet")
        return float(np.sqrt(np.mean(self.last["distances"] ** 2)))

    def fit_rms(self) -> float:
        """Root mean square distance of the points the loss fits, at the last evaluation
        (metres): weighted, without the points trimming leaves out or those beyond
        Huber's threshold (its linear, outlier part). `rms` for the l2 loss with unit
        weights; what a robust noise level is to be compared with otherwise."""
        if self.last is None:
            raise RuntimeError("no evaluation yet")
        r, w = self.last["distances"], np.array(self.last["weights"], dtype=float)
        return _fitted_rms(r, w, self.loss, self.delta)


def _trimmed(r: np.ndarray, w: np.ndarray, trim: float) -> tuple[np.ndarray, int]:
    """Weights w with the fraction trim of the farthest points set to 0, and how many are
    kept. The fraction is of the points weighed: a zero-weight point is out already,
    and trimming it would spare an outlier."""
    w = np.array(w, dtype=float)
    pos = np.flatnonzero(w > 0)
    keep = _kept(len(pos), trim)
    w[pos[np.argsort(r[pos], kind="stable")[keep:]]] = 0.0
    return w, keep


def _kept(weighed: int, trim: float) -> int:
    """How many of ``weighed`` points (of positive weight) a trim of ``trim`` keeps."""
    return int(np.ceil((1 - trim) * weighed))


def _fitted_rms(r: np.ndarray, w: np.ndarray, loss: str, delta: float | None) -> float:
    """RMS of distances r under weights w (trimming applied), less Huber's outliers."""
    w = np.array(w, dtype=float)
    if loss == "huber":
        w[r > delta] = 0.0
    if not w.any():  # every point beyond Huber's threshold: all of them, then
        return float(np.sqrt(np.mean(r**2)))
    return float(np.sqrt(w @ r**2 / w.sum()))


def fit_rms(distances: np.ndarray, loss: str = "l2", trim: float = 0.1,
            delta: float | None = None, weights: np.ndarray | None = None) -> float:
    """RMS distance of the points a loss fits (`Misfit.fit_rms` for given distances).

    Args:
        distances: each point's distance to the surface.
        loss, trim, delta: as `Misfit`'s.
        weights: the points' weights (ones when None).
    """
    r = np.asarray(distances, dtype=float)
    w = np.ones(len(r)) if weights is None else np.array(weights, dtype=float)
    if loss == "trimmed":
        w, _ = _trimmed(r, w, trim)
    return _fitted_rms(r, w, loss, delta)


__all__ = ["LOSSES", "TREE_MARGIN", "LinearSurface", "Misfit", "check_loss", "fit_rms",
           "load_points", "point_weights"]
