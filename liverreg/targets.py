"""Targets inside the volume: the P1 displacement at given points, and the registration error.

A target is a point of the reference (pre-operative) volume, e.g. a tumour or a
vessel bifurcation. Its predicted position is ``x + u(x)`` with ``u`` the P1
displacement interpolated in the tetrahedron that contains ``x``:

* every rank looks for the targets among the cells it owns (dolfinx's bounding
  box tree gives the candidates, through `_compat`; barycentric coordinates
  decide), so that each target is claimed once: by the rank whose cell contains
  it best (largest smallest barycentric coordinate; ties to the lowest rank);
* a target outside the mesh (a point near the surface of another mesh of the
  same organ, a little outside this one) is given the cell it is least outside
  of among the cells within its nearest centroid's distance plus four times the
  largest centroid-to-vertex distance of its `NEAR_CELLS` nearest cells (at least
  two of their diameters; a set defined over the whole mesh, so the answer does
  not depend on the partition), and the affine field of
  that cell is extrapolated: exact for an affine displacement, and within a cell
  size of the surface it is as good as the closest-point value; a target farther
  from the mesh's boundary than `FAR_OUTSIDE` mean boundary edges (or
  `FAR_OUTSIDE_BODY` of the body's size, if more) is refused (another frame or
  unit, not another mesh);
* the values are gathered, so every rank gets every target, in the given order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dolfinx import fem
from scipy.spatial import cKDTree

from . import _compat
from ._mpi import on_root
from .checks import body_size, format_length, mean_edge
from .mesh import Body

#: A point is inside a cell when its smallest barycentric coordinate is above -INSIDE_TOL.
INSIDE_TOL = 1e-10
#: Farthest a target may lie outside the mesh: this many mean edge lengths of its
#: boundary, or `FAR_OUTSIDE_BODY` of the body's size if more; beyond, it is refused,
#: not extrapolated. Another mesh or segmentation of the same organ differs from this
#: one by a fraction of an edge or a few millimetres; a target in another unit or
#: frame is off by far more.
FAR_OUTSIDE = 2.0
FAR_OUTSIDE_BODY = 0.05
#: A target outside the mesh is given the least-outside cell among those within its
#: nearest centroid's distance plus 4 times the largest centroid-to-vertex distance of
#: its NEAR_CELLS nearest cells (over the whole mesh).
NEAR_CELLS = 8
#: (target, cell) pairs tested at once (memory: about 0.3 kB each)
PICK_CHUNK = 50_000


def barycentric_tet(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (k, 4) of points (k, 3) in tetrahedra (k, 4, 3)."""
    x0 = vertices[:, 0]
    M = np.transpose(vertices[:, 1:] - x0[:, None, :], (0, 2, 1))  # columns x_i - x_0
    lam = np.linalg.solve(M, (points - x0)[:, :, None])[:, :, 0]
    return np.column_stack([1.0 - lam.sum(axis=1), lam])


def _best_per_point(point: np.ndarray, score: np.ndarray, n: int) -> np.ndarray:
    """Index into (point, score) pairs of the highest score of each point (-1: none)."""
    best = np.full(n, -1, dtype=np.int64)
    if len(point) == 0:
        return best
    order = np.lexsort((-score, point))  # by point, then best score first
    first = np.ones(len(order), bool)
    first[1:] = point[order][1:] != point[order][:-1]
    best[point[order][first]] = order[first]
    return best


@dataclass
class TREStats:
    """Target registration errors (m) and their summary."""

    errors: np.ndarray

    @property
    def mean(self) -> float:
        return float(np.mean(self.errors))

    @property
    def std(self) -> float:
        return float(np.std(self.errors))

    @property
    def median(self) -> float:
        return float(np.median(self.errors))

    @property
    def max(self) -> float:
        return float(np.max(self.errors))

    def as_dict(self) -> dict:
        return {"mean": self.mean, "std": self.std, "median": self.median, "max": self.max}


def tre(predicted: np.ndarray, true: np.ndarray) -> TREStats:
    """Target registration error: distances between predicted and true positions."""
    predicted, true = np.asarray(predicted, float), np.asarray(true, float)
    if predicted.shape != true.shape or predicted.ndim != 2 or predicted.shape[1] != 3:
        raise ValueError(f"predicted and true targets must be two (k, 3) arrays of the same "
                         f"shape, got {predicted.shape} and {true.shape}")
    return TREStats(np.linalg.norm(predicted - true, axis=1))


class TargetInterpolator:
    """Interpolation of P1 nodal fields of a body at fixed reference points.

    Args:
        body: the body (any MPI distribution).
        targets: (k, 3) points of the reference configuration (the same on every
            rank; rank 0's are used).

    Attributes:
        outside: boolean mask of the targets that no cell contains (extrapolated).
        distance_outside: each one's distance to the mesh's boundary (0 inside).
        edge, size: the boundary's mean edge length and the body's bounding-box
            diagonal (NaN when every target is inside).
    """

    def __init__(self, body: Body, targets: np.ndarray):
        targets = np.asarray(body.comm.bcast(np.asarray(targets, dtype=float), root=0))
        if targets.ndim != 2 or targets.shape[1] != 3 or not np.all(np.isfinite(targets)):
            raise ValueError(f"targets must be a finite (k, 3) array, got shape {targets.shape}")
        self.body, self.targets = body, targets
        # the boundary's mean edge length and the body's size (bounding-box diagonal),
        # when a target is outside
        self.edge = self.size = np.nan
        msh, k = body.mesh, len(targets)
        n_own = msh.topology.index_map(msh.topology.dim).size_local
        geo = _compat.geometry_dofmap(msh)[:n_own]
        X = msh.geometry.x[:, :3]
        cells = np.arange(n_own, dtype=np.int32)

        # candidates from the bounding box tree, decided by barycentric coordinates
        comm = body.comm
        score = np.full(k, -np.inf)
        cell = np.full(k, -1, dtype=np.int64)
        lam = np.zeros((k, 4))
        centroids = X[geo].mean(axis=1) if n_own > 0 else np.zeros((0, 3))
        if n_own > 0 and k > 0:
            tree = _compat.bounding_box_tree(msh, msh.topology.dim, cells)
            offsets, cand = _compat.point_collisions(tree, targets)
            pt = np.repeat(np.arange(k), np.diff(offsets))
            self._pick(pt, cand, targets, X, geo, score, cell, lam)
        # targets in no cell of any rank: refused when far from the boundary, else the
        # least-outside cell among those whose centroid is within the reach of the
        # module doc, over the whole mesh (so the candidates do not depend on the
        # partition)
        best_inside = np.max(np.array(comm.allgather(score)), axis=0) if k else np.zeros(0)
        missing = np.flatnonzero(best_inside < -INSIDE_TOL)
        self.distance_outside = np.zeros(k)
        if len(missing):
            d = self._distance_to_boundary(body, targets[missing])
            self.distance_outside[missing] = d
            limit = max(FAR_OUTSIDE * self.edge, FAR_OUTSIDE_BODY * self.size)
            far = d > limit
            if far.any():
                # extrapolation is for points a little outside (another mesh of the
                # organ); this far, the targets are in another frame or unit
                raise ValueError(
                    f"{int(far.sum())} of {k} targets lie outside the mesh by more than "
                    f"{format_length(limit)} (the larger of {FAR_OUTSIDE:g} boundary edges and "
                    f"{FAR_OUTSIDE_BODY:.0%} of the body's size; up to "
                    f"{format_length(d.max())}): are they in the model's frame and units?")
            # the nearest centroids over every rank (distance, and the cell's radius:
            # its centroid's largest distance to a vertex)
            m, kk = len(missing), min(NEAR_CELLS, n_own)
            dist, rad = np.zeros((m, 0)), np.zeros((m, 0))
            if kk:
                dist, idx = cKDTree(centroids).query(targets[missing], k=kk)
                dist, idx = dist.reshape(m, kk), idx.reshape(m, kk)
                rad = np.max(np.linalg.norm(X[geo[idx]] - centroids[idx][:, :, None, :],
                                            axis=3), axis=2)
            pairs = comm.allgather((dist, rad))
            dist = np.hstack([a for a, _ in pairs])
            rad = np.hstack([b for _, b in pairs])
            order = np.argsort(dist, axis=1, kind="stable")[:, :NEAR_CELLS]
            rows = np.arange(m)[:, None]
            reach = dist[rows, order][:, 0] + 4.0 * rad[rows, order].max(axis=1)
            if n_own:
                balls = cKDTree(centroids).query_ball_point(targets[missing], reach)
                pt = np.repeat(missing, [len(b) for b in balls])
                cand = np.concatenate([np.asarray(b, dtype=np.int64) for b in balls])
                self._pick(pt, cand, targets, X, geo, score, cell, lam)

        # one owner per target: the best score over ranks, ties to the lowest rank
        all_scores = np.array(comm.allgather(score))  # (ranks, k)
        owner = np.argmax(all_scores, axis=0)
        best = all_scores[owner, np.arange(k)] if k else np.zeros(0)
        if k and not np.all(np.isfinite(best)):
            raise ValueError("some targets could not be located in the mesh")
        mine = np.flatnonzero(owner == comm.rank)
        self._index = mine
        self._weights = lam[mine]
        self._dofs = _compat.dofmap_list(body.V)[cell[mine]]
        self.outside = np.zeros(k, dtype=bool)
        self.outside[missing] = True

    def _distance_to_boundary(self, body: Body, points: np.ndarray) -> np.ndarray:
        """Distances of points to the mesh's boundary (rank 0's, on every rank); sets
        ``edge``, the boundary's mean edge length, and ``size``, the body's."""
        import igl

        from .zones import boundary_triangles

        def compute():
            X = np.ascontiguousarray(body.input_points, dtype=float)
            tris = np.ascontiguousarray(boundary_triangles(body.input_cells)[0])
            d2 = igl.point_mesh_squared_distance(np.ascontiguousarray(points), X, tris)[0]
            return np.sqrt(np.maximum(d2, 0.0)), mean_edge(X, tris)

        d, self.edge = on_root(body.comm, compute)
        self.size = body_size(body.input_points)
        return d

    @staticmethod
    def _pick(pt, cand, targets, X, geo, score, cell, lam) -> None:
        """Keep, for each point, the candidate cell with the best smallest barycentric
        (in chunks of `PICK_CHUNK` pairs: a target outside has hundreds of candidates)."""
        for i in range(0, len(pt), PICK_CHUNK):
            p, c = pt[i:i + PICK_CHUNK], cand[i:i + PICK_CHUNK]
            b = barycentric_tet(targets[p], X[geo[c]])
            s = b.min(axis=1)
            best = _best_per_point(p, s, len(targets))
            has = np.flatnonzero(best >= 0)
            better = has[s[best[has]] > score[has]]
            j = best[better]
            score[better], cell[better], lam[better] = s[j], c[j], b[j]

    def __call__(self, values) -> np.ndarray:
        """The field at the targets, (k, c), on every rank.

        Args:
            values: a `dolfinx.fem.Function` of the body's space, or its local block
                values (n_local, c), owned then ghosts, as ``u.x.array.reshape(-1, 3)``.
        """
        if isinstance(values, fem.Function):
            values = values.x.array.reshape(-1, 3)
        values = np.asarray(values)
        local = np.einsum("ij,ijk->ik", self._weights, values[self._dofs])
        out = np.zeros((len(self.targets), values.shape[1]))
        for idx, val in self.body.comm.allgather((self._index, local)):
            out[idx] = val
        return out

    def from_input_order(self, values: np.ndarray) -> np.ndarray:
        """The field at the targets from an input-ordered nodal field (n_input, c)."""
        return self(self.body.from_input_order(values))

    def positions(self, displacement: np.ndarray) -> np.ndarray:
        """Deformed target positions ``x + u(x)`` from an input-ordered displacement."""
        return self.targets + self.from_input_order(displacement)


__all__ = ["TREStats", "TargetInterpolator", "barycentric_tet", "tre"]
