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

In parallel every rank holds the whole deformed matching surface (gathered, it
is small) and returns the derivative on the dofs it owns.
"""

from __future__ import annotations

import igl
import numpy as np
from scipy.spatial import cKDTree

from .checks import check_cloud, triangle_reach
from .mesh import Body
from .pointcloud import read_cloud

LOSSES = ("l2", "huber", "trimmed")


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
        points: (m, 3) observed points (metres), or a file of them.
        weights: optional per-point weights (m,), >= 0, not all zero.
        loss: ``"l2"`` (default), ``"huber"`` (quadratic up to ``delta``, then
            linear: outliers pull with a bounded force) or ``"trimmed"`` (the
            fraction ``trim`` of points farthest from the surface is ignored at
            each evaluation).
        delta: Huber threshold (metres), required for ``"huber"``.
        trim: fraction in [0, 1) of points dropped by ``"trimmed"``.
    """

    def __init__(self, body: Body, points, weights=None, loss: str = "l2",
                 delta: float | None = None, trim: float = 0.1):
        if "matching" not in body.zones or len(body.zones["matching"].triangles) == 0:
            raise ValueError("the body has no matching zone with triangles")
        if loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
        if loss == "huber" and not (delta is not None and delta > 0):
            raise ValueError("the huber loss needs a threshold delta > 0 (metres)")
        if loss == "trimmed" and not 0 <= trim < 1:
            raise ValueError(f"trim must be in [0, 1), got {trim}")
        self.body, self.loss, self.delta, self.trim = body, loss, delta, trim
        zone = body.zones["matching"]
        self.nodes = np.unique(zone.triangles)  # the surface; isolated zone nodes play no part
        self.triangles = np.ascontiguousarray(
            np.searchsorted(self.nodes, zone.triangles).astype(np.int64))
        self.reference = body.input_points[self.nodes]
        self._pos, self._dofs = body.owned_dofs(self.nodes)
        self._serial = body.comm.size == 1
        #: counts of closest-point queries: on the near subset, and subset (re)choices
        self.queries = {"subset": 0, "anchor": 0}
        self._radius = None  # first radius tried when a subset is chosen
        self._node_tree = cKDTree(self.reference)
        self._reach = triangle_reach(self.reference, self.triangles)
        self.set_points(points, weights)

    def set_points(self, points, weights=None) -> None:
        """Observe another cloud (e.g. the next camera frame), keeping the surface set-up.

        Args:
            points: (m, 3) observed points (metres), or a file of them.
            weights: optional per-point weights (m,), >= 0, not all zero.
        """
        pts = load_points(points)
        m = len(pts)
        if weights is None:
            w = np.ones(m)
        else:
            w = np.asarray(weights, dtype=float).ravel()
            if w.shape != (m,) or np.any(w < 0) or not w.any() or not np.all(np.isfinite(w)):
                raise ValueError(f"weights must be {m} finite values >= 0, not all zero")
        #: warnings on the cloud (duplicated points); bad clouds raise `CloudError`
        self.warnings = check_cloud(pts, self.reference, self.triangles, self.body.input_points,
                                    tree=self._node_tree, reach=self._reach)
        self.points, self.weights = np.ascontiguousarray(pts), w
        self._cloud_tree = cKDTree(self.points)
        self._near = None  # (anchor state, R, subset, its triangles): chosen at first use
        self.last = None  # details of the last evaluation, for diagnostics

    def surface_displacement(self, u_local: np.ndarray) -> np.ndarray:
        """Displacement (n_match, 3) of the matching nodes, on every rank.

        Args:
            u_local: local block values of the displacement, (n_local, 3).
        """
        if self._serial:
            return u_local[self._dofs]
        out = np.empty((len(self.nodes), 3))
        for pos, val in self.body.comm.allgather((self._pos, u_local[self._dofs])):
            out[pos] = val
        return out

    def surface_value_and_gradient(self, u_match: np.ndarray) -> tuple[float, np.ndarray]:
        """J and dJ/du on the matching nodes (n_match, 3), given their displacement."""
        X = np.ascontiguousarray(self.reference + u_match)
        y = self.points
        tri, proj = self._closest(X)
        res = proj - y
        r = np.linalg.norm(res, axis=1)
        w = self.weights.copy()
        m = len(y)
        if self.loss == "trimmed":
            keep = int(np.ceil((1 - self.trim) * m))
            drop = np.argsort(r, kind="stable")[keep:]
            w[drop] = 0.0
            m = keep
        if self.loss == "huber":
            far = r > self.delta
            rho = np.where(far, self.delta * r - self.delta**2 / 2, r**2 / 2)
            scale = np.where(far, self.delta / np.maximum(r, 1e-300), 1.0)
        else:
            rho, scale = r**2 / 2, np.ones_like(r)
        value = float(w @ rho) / m
        f = self.triangles[tri]
        lam = _barycentric(proj, X[f[:, 0]], X[f[:, 1]], X[f[:, 2]])
        coef = (w * scale / m)[:, None] * res
        contrib = (lam[:, :, None] * coef[:, None, :]).reshape(-1, 3)
        idx = f.ravel()
        grad = np.column_stack([np.bincount(idx, weights=contrib[:, d], minlength=len(X))
                                for d in range(3)])
        self.last = {"distances": r, "projections": proj, "triangles": tri, "weights": w,
                     "barycentric": lam}
        return value, grad

    def _closest(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest triangle (index into ``triangles``) and point of each cloud point at X."""
        y = self.points
        if self._near is not None:
            Xa, R, subset, tris = self._near
            delta = float(np.sqrt(np.max(np.einsum("ij,ij->i", X - Xa, X - Xa))))
            if delta < R:
                sq, t, p = igl.point_mesh_squared_distance(y, X, tris)
                self.queries["subset"] += 1
                if sq.max() <= (R - delta) ** 2:  # no left-out triangle can be closer
                    return subset[t], p
        # choose the subset anew at X: start from the last radius, double until proven
        self.queries["anchor"] += 1
        T = self.triangles
        corners = X[T]
        centre = corners.mean(axis=1)
        radius = np.sqrt(np.max(np.einsum("ijk,ijk->ij", corners - centre[:, None],
                                          corners - centre[:, None]), axis=1))
        R = self._radius if self._radius is not None else float(radius.mean())
        while True:
            d, _ = self._cloud_tree.query(centre, distance_upper_bound=R + radius.max())
            subset = np.flatnonzero(d <= R + radius)
            if len(subset) == 0:
                R *= 2.0
                continue
            if len(subset) == len(T):
                _, t, p = igl.point_mesh_squared_distance(y, X, T)
                self._near = None
                return t, p
            tris = np.ascontiguousarray(T[subset])
            sq, t, p = igl.point_mesh_squared_distance(y, X, tris)
            dmax = float(np.sqrt(sq.max()))
            if dmax <= R:
                # next time, leave room for the state to move about as far as the
                # points are off now (a failed check only costs a new choice)
                self._radius = 2.0 * dmax + 0.25 * float(radius.mean())
                self._near = (X.copy(), R, subset, tris)
                return subset[t], p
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


__all__ = ["LOSSES", "Misfit", "load_points"]
