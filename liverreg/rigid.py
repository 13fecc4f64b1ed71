"""Rigid pre-alignment: trimmed ICP of a model surface onto a point cloud.

The transform T sought maps the model (pre-operative frame) onto the cloud
(intra-operative frame): ``cloud ~ T(surface)``. Each iteration moves the cloud by
T^-1 towards the fixed model surface, so that the closest points and normals are
those of the model's own triangles (exact point-to-triangle projection, libigl):

* point-to-plane (Chen & Medioni): the linearised rigid step minimising the
  squared distances along the surface normals, a 6 x 6 least-squares problem
  (for a point whose closest point is on an edge or corner of the surface, the
  plane normal to its residual: the exact linearisation of its distance);
  it converges fast (quadratically for a zero-residual fit) and lets the cloud
  slide along the surface, as a partial cloud must;
* point-to-point (Kabsch/Umeyama, scipy's ``Rotation.align_vectors``) as the
  fallback when the point-to-plane system is ill-conditioned (a flat or
  cylindrical patch leaves a sliding motion undetermined) or when the
  point-to-plane step, halved up to `STEP_HALVINGS` times, does not decrease
  the trimmed error.

Trimming (Chetverikov's trimmed ICP): at each iteration only the inliers are used,
either a fixed fraction of the closest points, or (``trim="auto"``) the points
whose distance is below 3 robust standard deviations of the distances (the
median absolute distance over 0.6745, the half-normal median), so that gross
outliers (spurious points, instruments) do not pull the alignment.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import igl
import numpy as np
from scipy.spatial.transform import Rotation

from .checks import spread

#: Condition number of the point-to-plane normal matrix above which it is not trusted.
MAX_CONDITION = 1e8


@dataclass
class RigidResult:
    """What the rigid alignment found.

    Attributes:
        matrix: 4x4 homogeneous transform from the model frame to the cloud frame.
        rms: root mean square distance of the inliers at the end (m).
        rms_all: root mean square distance of every cloud point at the end (m).
        inliers: boolean mask over the cloud points used at the last iteration.
        iterations: number of iterations run.
        converged: whether the step fell below the tolerance before the limit.
        history: inlier RMS distance before each iteration (m).
    """

    matrix: np.ndarray
    rms: float
    rms_all: float
    inliers: np.ndarray
    iterations: int
    converged: bool
    history: list[float] = field(default_factory=list)

    @property
    def rotation(self) -> np.ndarray:
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.matrix[:3, 3]

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map model-frame points to the cloud frame."""
        return apply_transform(self.matrix, points)


def as_transform(matrix) -> np.ndarray:
    """Check a user's 4x4 rigid transform (or None: the identity)."""
    if matrix is None:
        return np.eye(4)
    T = np.asarray(matrix, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"a rigid transform must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0 \
            or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("the 4x4 matrix is not a rigid transform (rotation and translation)")
    return T


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (n, 3) mapped by a 4x4 homogeneous transform."""
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def compose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4x4 transform x -> R x + t."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def kabsch(source: np.ndarray, target: np.ndarray, weights=None) -> np.ndarray:
    """Best rigid transform (4x4) of ``source`` onto ``target`` in least squares.

    The Kabsch/Umeyama solution without scaling, by scipy's ``align_vectors``
    on the centred point sets.
    """
    source, target = np.asarray(source, float), np.asarray(target, float)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    cs = w @ source / w.sum()
    ct = w @ target / w.sum()
    if len(source) < 3:
        return compose(np.eye(3), ct - cs)
    with warnings.catch_warnings():
        # point sets on a line (an ICP's far trial) have no unique rotation: scipy says
        # so (>= 1.11) and returns one of the least-squares answers, which serves
        warnings.filterwarnings("ignore", "Optimal rotation is not uniquely",
                                category=UserWarning)
        rot, _ = Rotation.align_vectors(target - ct, source - cs, weights=w)
    R = rot.as_matrix()
    return compose(R, ct - R @ cs)


def _surface_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    n = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]],
                 vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _inliers(d: np.ndarray, trim, floor: float = 0.0) -> np.ndarray:
    """Boolean mask of the points kept by the trimming rule (distances d).

    ``floor``: distances below it (round-off of an exact fit) are never outliers.
    """
    m = len(d)
    if trim == "auto":
        scale = np.median(d) / 0.6745  # robust sigma of half-normal distances
        keep = d <= max(3.0 * scale, floor)
        if keep.sum() < max(3, m // 2):  # never fewer than half: the rule is a guard only
            keep = np.zeros(m, bool)
            keep[np.argsort(d, kind="stable")[: max(3, m // 2)]] = True
        return keep
    n_keep = max(3, int(np.ceil((1.0 - trim) * m)))
    keep = np.zeros(m, bool)
    keep[np.argsort(d, kind="stable")[:n_keep]] = True
    return keep


def _point_to_plane_step(y, p, n, scale: float = 1.0, w=None) -> np.ndarray | None:
    """Linearised rigid step (4x4) moving points y onto the planes (p, n), or None.

    ``scale`` < 1 shortens the step (rotation vector and translation alike); ``w``:
    the points' weights in the least squares (ones by default).
    """
    # rotate about the cloud's centre: better conditioned
    c = y.mean(axis=0) if w is None else w @ y / w.sum()
    y, p = y - c, p - c
    A = np.hstack([np.cross(y, n), n])
    b = np.einsum("ij,ij->i", p - y, n)
    if w is not None:
        sw = np.sqrt(w)
        A, b = sw[:, None] * A, sw * b
    H = A.T @ A
    # scale rotations by the cloud's size so that the condition number is unit-free
    L = max(np.sqrt(np.mean(np.sum(y**2, axis=1))), 1e-300)
    D = np.diag([1 / L, 1 / L, 1 / L, 1.0, 1.0, 1.0])
    Hs = D @ H @ D
    if not np.all(np.isfinite(Hs)) or np.linalg.cond(Hs) > MAX_CONDITION:
        return None
    x = scale * (D @ np.linalg.solve(Hs, D @ (A.T @ b)))
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    return compose(R, x[3:] + c - R @ c)


#: Halvings of a point-to-plane step that raises the error, before the fallback.
STEP_HALVINGS = 4


def _checked_surface(vertices, triangles) -> tuple[np.ndarray, np.ndarray]:
    """The model surface as libigl takes it, or a ValueError saying what is wrong (libigl
    itself reads out of bounds on a transposed or out-of-range triangle array)."""
    V = np.ascontiguousarray(vertices, dtype=float)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 3:
        raise ValueError(f"ICP vertices must be (n >= 3, 3) finite coordinates, got shape "
                         f"{V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError("ICP vertices must be (n >= 3, 3) finite coordinates, got NaN or inf "
                         "values")
    T = np.asarray(triangles)
    if T.ndim != 2 or T.shape[1] != 3 or len(T) < 1:
        raise ValueError(f"ICP triangles must be (k >= 1, 3) vertex indices, got shape {T.shape}")
    if not np.issubdtype(T.dtype, np.integer):
        if not (np.all(np.isfinite(T)) and np.array_equal(T, np.round(T))):
            raise ValueError("ICP triangles must be integer vertex indices")
    F = np.ascontiguousarray(T, dtype=np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"ICP triangles index vertices {F.min()}..{F.max()}, but there are "
                         f"{len(V)} vertices (0-based)")
    return V, F


def icp(cloud: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, init=None,
        trim="auto", max_iterations: int = 100, tol: float = 1e-10, rtol: float = 1e-6,
        method: str = "point_to_plane", weights=None) -> RigidResult:
    """Rigid alignment of a triangulated model surface onto a point cloud.

    Args:
        cloud: (m, 3) observed points (cloud frame).
        vertices, triangles: the model surface (model frame), e.g. the matching zone.
        init: optional 4x4 initial transform model -> cloud (identity by default).
        trim: fraction in [0, 1) of the farthest points ignored at each iteration,
            or ``"auto"`` (distances above 3 robust standard deviations).
        max_iterations: bound on the iterations.
        tol: stop when the step moves every cloud point by less than ``tol`` times
            the cloud's size,
        rtol: or when the inlier RMS distance decreases by less than this
            fraction in an iteration (a noisy cloud never fits exactly).
        method: ``"point_to_plane"`` (with point-to-point fallback) or
            ``"point_to_point"``.
        weights: optional per-point weights (m,) >= 0 of the squared distances (a
            point of weight 0 plays no part; trimming is among the others); the RMS
            distances reported are weighted alike.

    Returns:
        A `RigidResult`.
    """
    cloud = np.asarray(cloud, dtype=float)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) < 3:
        raise ValueError(f"ICP needs an (m >= 3, 3) cloud, got shape {cloud.shape}")
    if not np.all(np.isfinite(cloud)):
        raise ValueError(f"ICP cloud has {np.count_nonzero(~np.isfinite(cloud).all(axis=1))} "
                         "points with NaN or inf coordinates")
    V, F = _checked_surface(vertices, triangles)
    if method not in ("point_to_plane", "point_to_point"):
        raise ValueError(f"method must be 'point_to_plane' or 'point_to_point', got {method!r}")
    if trim != "auto" and not (0 <= float(trim) < 1):
        raise ValueError(f"trim must be 'auto' or in [0, 1), got {trim!r}")
    if int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    w = None if weights is None else np.asarray(weights, dtype=float).ravel()
    if w is not None and (w.shape != (len(cloud),) or not np.all(np.isfinite(w))
                          or np.any(w < 0) or np.count_nonzero(w) < 3):
        raise ValueError(f"ICP weights must be {len(cloud)} finite values >= 0, at least 3 of "
                         "them positive")
    active = np.ones(len(cloud), bool) if w is None else w > 0
    normals = _surface_normals(V, F)
    tree = igl.AABB()
    tree.init(V, F)
    size = max(spread(cloud), 1e-300)

    A = invert(as_transform(init))  # cloud frame -> model frame
    history: list[float] = []
    converged, it = False, 0

    def closest(Ak):
        y = apply_transform(Ak, cloud)
        d2, tri, p = tree.squared_distance(V, F, y)
        return y, np.sqrt(np.maximum(d2, 0.0)), np.asarray(tri, dtype=np.int64), p

    def inliers(d):
        keep = np.zeros(len(d), bool)
        keep[active] = _inliers(d[active], trim, 1e-9 * size)
        return keep

    def rms(d, keep):
        if w is None:
            return float(np.sqrt(np.mean(d[keep] ** 2)))
        return float(np.sqrt(w[keep] @ d[keep] ** 2 / w[keep].sum()))

    def wk(keep):
        return None if w is None else w[keep]

    y, d, tri, p = closest(A)
    keep = inliers(d)
    for it in range(1, int(max_iterations) + 1):  # noqa: B007 - the count is returned
        err = rms(d, keep)
        history.append(err)
        step = None
        if method == "point_to_plane":
            # a Gauss-Newton step, halved while it raises the error of the same inliers
            # (the linearisation overshoots where the closest triangles change)
            # the plane of each point is normal to its residual: the triangle's plane for a
            # projection inside a triangle, and the exact linearisation of the distance
            # for one on an edge or a corner (a cloud overhanging the surface's border)
            res = p[keep] - y[keep]
            dist = np.linalg.norm(res, axis=1, keepdims=True)
            n_k = np.where(dist > 1e-9 * size, res / np.maximum(dist, 1e-300),
                           normals[tri[keep]])
            for k in range(STEP_HALVINGS + 1):
                step = _point_to_plane_step(y[keep], p[keep], n_k, 0.5**k, wk(keep))
                if step is None:
                    break
                A_try = step @ A
                y2, d2, tri2, p2 = closest(A_try)
                if rms(d2, keep) <= err * (1 + 1e-12) + 1e-300:
                    break
                step = None
        if step is None:
            step = kabsch(y[keep], p[keep], wk(keep))
            A_try = step @ A
            y2, d2, tri2, p2 = closest(A_try)
        move = np.max(np.linalg.norm(y2[active] - y[active], axis=1))
        gain = err - rms(d2, keep)
        A, y, d, tri, p = A_try, y2, d2, tri2, p2
        keep = inliers(d)
        if move <= tol * size or gain <= rtol * err:
            converged = True
            break
    T = invert(A)
    T[3] = [0, 0, 0, 1]
    return RigidResult(matrix=T, rms=rms(d, keep), rms_all=rms(d, active), inliers=keep,
                       iterations=it, converged=converged, history=history)


__all__ = ["RigidResult", "apply_transform", "as_transform", "compose", "icp", "invert",
           "kabsch"]
