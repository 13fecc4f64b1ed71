"""Synthetic sparse-data cases: a deformed organ seen partially, with its true interior targets.

No hospital data leaves the hospital, so the benchmark makes its own, in the
setting of the Sparse Data Challenge:

1. smooth random contact loads on the hidden (``loaded``, posterior) face: 1 to 3
   round patches, each a traction of profile (1 - (d/r)^2)^2 pushing roughly
   along the inward normal (tilted by up to 30 degrees), the whole load scaled
   so that the peak deformation (displacement without the body's best rigid
   motion, see ``peak_of``) is 5-15 mm;
2. a forward solve with the chosen material;
3. a cloud sampled uniformly by area on a random connected patch of the deformed
   ``matching`` (anterior) surface, grown from a random triangle in order of
   distance along the surface until it covers the drawn fraction of that surface;
4. isotropic Gaussian noise, and optionally a rigid misalignment (a rotation of
   up to 10 degrees about an axis through the organ's centroid and a shift of up
   to 2 cm) applied to the cloud and to the true targets;
5. about 150 interior targets (uniform by volume, at least ``target_depth`` from
   the surface) with their true deformed positions.

A case holds points only, no mesh: generate on one mesh and register on another
(refined or re-meshed) of the same organ, so that there is no inverse crime.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

import igl
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.transform import Rotation

from .control import Control
from .forward import ForwardModel
from .materials import Material
from .mesh import Body
from .rigid import apply_transform, compose, kabsch
from .targets import TargetInterpolator
from .zones import boundary_triangles, outward_normals, triangle_keys

#: The coverage bands of the benchmark: fraction of the matching surface's area seen.
COVERAGE_BANDS = ((0.20, 0.28), (0.28, 0.36), (0.36, 0.44))


@dataclass
class SparseCase:
    """One synthetic sparse-data case.

    Attributes:
        cloud: (m, 3) observed points, in the cloud (intra-operative) frame.
        targets: (k, 3) target positions in the reference (model) frame.
        targets_true: (k, 3) their true deformed positions, in the cloud frame.
        misalignment: 4x4 true rigid transform model frame -> cloud frame.
        noise: standard deviation of the noise per coordinate (m).
        coverage: fraction of the matching surface's area the cloud covers.
        metadata: how the case was made (seed, loads, peak, material, mesh, ...).
    """

    cloud: np.ndarray
    targets: np.ndarray
    targets_true: np.ndarray
    misalignment: np.ndarray
    noise: float
    coverage: float
    metadata: dict = field(default_factory=dict)

    def save(self, path: str | os.PathLike) -> None:
        """Write the case to a ``.npz`` file (the metadata as JSON inside)."""
        np.savez(path, cloud=self.cloud, targets=self.targets, targets_true=self.targets_true,
                 misalignment=self.misalignment, noise=self.noise, coverage=self.coverage,
                 metadata=json.dumps(self.metadata))

    @classmethod
    def load(cls, path: str | os.PathLike) -> SparseCase:
        """Read a case written by `save`."""
        with np.load(path, allow_pickle=False) as f:
            return cls(cloud=f["cloud"], targets=f["targets"], targets_true=f["targets_true"],
                       misalignment=f["misalignment"], noise=float(f["noise"]),
                       coverage=float(f["coverage"]),
                       metadata=json.loads(str(f["metadata"])))


def input_tetrahedra(body: Body) -> np.ndarray:
    """The body's tetrahedra in input node numbering, (c, 4), on every rank.

    In dolfinx's cell order, rank after rank, not the file's (`Body.input_cells`):
    the seeded cases of ``benchmarks/sparse_registration.py`` were drawn from this
    order, so changing it would change them (and it depends on the partition).
    """
    from . import _compat

    msh = body.mesh
    n_own = msh.topology.index_map(msh.topology.dim).size_local
    node_input = np.asarray(msh.geometry.input_global_indices, dtype=np.int64)
    local = node_input[_compat.geometry_dofmap(msh)[:n_own]]
    return np.concatenate(body.comm.allgather(local))


def triangle_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    p = points[triangles]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def sample_on_triangles(points, triangles, n, rng) -> np.ndarray:
    """n points uniform by area on a triangulated surface."""
    a = triangle_areas(points, triangles)
    t = rng.choice(len(triangles), size=n, p=a / a.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return np.einsum("ij,ijk->ik", w, points[triangles[t]])


def connected_patch(points, triangles, fraction, rng) -> np.ndarray:
    """Indices of a connected set of triangles covering ``fraction`` of the area.

    Grown from a random triangle in order of distance along the surface
    (Dijkstra on the triangle adjacency graph, centroid to centroid).
    """
    a = triangle_areas(points, triangles)
    c = points[triangles].mean(axis=1)
    # triangles sharing an edge
    edges = np.sort(triangles[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(triangles)), 3)
    key = edges[:, 0] * (len(points) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    i, j = owner[order][:-1][same], owner[order][1:][same]
    w = np.linalg.norm(c[i] - c[j], axis=1)
    G = sp.coo_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])),
                      shape=(len(triangles),) * 2).tocsr()
    seed = rng.choice(len(triangles), p=a / a.sum())
    dist = dijkstra(G, indices=seed)
    reach = np.flatnonzero(np.isfinite(dist))
    reach = reach[np.argsort(dist[reach], kind="stable")]
    cum = np.cumsum(a[reach])
    n = int(np.searchsorted(cum, fraction * a.sum())) + 1
    return reach[:min(n, len(reach))]


def interior_points(points, tets, n, rng, depth, boundary=None) -> np.ndarray:
    """n points uniform by volume at least ``depth`` from the boundary surface."""
    p = points[tets]
    vol = np.abs(np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                           p[:, 3] - p[:, 0])) / 6.0
    if boundary is None:
        boundary, _ = boundary_triangles(tets)
    V = np.ascontiguousarray(points)
    F = np.ascontiguousarray(boundary, dtype=np.int64)
    out = np.empty((0, 3))
    for _ in range(50):
        m = 4 * n
        t = rng.choice(len(tets), size=m, p=vol / vol.sum())
        w = rng.dirichlet(np.ones(4), size=m)  # uniform in a tetrahedron
        x = np.einsum("ij,ijk->ik", w, p[t])
        d2, _, _ = igl.point_mesh_squared_distance(x, V, F)
        out = np.vstack([out, x[d2 >= depth**2]])
        if len(out) >= n:
            return out[:n]
    raise ValueError(f"could not place {n} targets {depth} m deep in the volume: "
                     "is the organ thinner than twice the depth?")


def random_rigid(rng, centre, max_angle_deg: float, max_shift: float) -> np.ndarray:
    """A random rigid motion: rotation about an axis through ``centre``, then a shift."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, max_angle_deg))
    R = Rotation.from_rotvec(angle * axis).as_matrix()
    d = rng.normal(size=3)
    shift = rng.uniform(0.0, max_shift) * d / np.linalg.norm(d)
    centre = np.asarray(centre, float)
    return compose(R, centre - R @ centre + shift)


def contact_traction(body: Body, control: Control, tets: np.ndarray, rng,
                     n_patches: int) -> tuple[np.ndarray, list[dict]]:
    """A smooth random contact traction on the loaded zone (unit scale), and its patches."""
    P = body.input_points
    bnd, opp = boundary_triangles(tets)
    normals = outward_normals(P, bnd, opp)
    loaded = np.isin(triangle_keys(bnd, body.n_input),
                     triangle_keys(body.zones["loaded"].triangles, body.n_input))
    vn = np.zeros((body.n_input, 3))
    area = triangle_areas(P, bnd[loaded])
    for k in range(3):  # area-weighted vertex normals of the loaded surface
        np.add.at(vn, bnd[loaded][:, k], normals[loaded] * area[:, None])
    nodes = control.nodes
    x = P[nodes]
    diag = np.linalg.norm(P.max(axis=0) - P.min(axis=0))
    c = np.zeros((len(nodes), 3))
    patches = []
    for _ in range(n_patches):
        centre = int(rng.choice(nodes))
        radius = rng.uniform(0.10, 0.20) * diag
        n_in = -vn[centre] / np.linalg.norm(vn[centre])
        # a push along the inward normal, tilted by up to 30 degrees
        tilt = np.radians(rng.uniform(0.0, 30.0))
        t = np.cross(n_in, rng.normal(size=3))
        t /= np.linalg.norm(t)
        direction = np.cos(tilt) * n_in + np.sin(tilt) * t
        weight = rng.uniform(0.5, 1.0)
        d = np.linalg.norm(x - P[centre], axis=1)
        profile = np.where(d < radius, (1 - (d / radius) ** 2) ** 2, 0.0)
        c += weight * profile[:, None] * direction
        patches.append({"centre_node": centre, "centre": P[centre].tolist(),
                        "radius": float(radius), "direction": direction.tolist(),
                        "weight": float(weight)})
    return c.ravel(), patches


def _peak(body: Body, model: ForwardModel, peak_of: str) -> float:
    """Largest displacement of a node, or of its deformation (the body's best rigid
    motion removed)."""
    u = body.to_input_order(model.u.x.array.reshape(-1, 3), fill=0.0)
    if peak_of == "deformation":
        P = body.input_points
        u = P + u - apply_transform(kabsch(P, P + u), P)
    return float(np.linalg.norm(u, axis=1).max())


def generate_sparse_case(body: Body, material: Material, seed: int,
                         coverage: tuple[float, float] = COVERAGE_BANDS[1], noise: float = 0.0,
                         misalign: bool = False, n_patches: int | None = None,
                         peak: tuple[float, float] = (0.005, 0.015), n_targets: int = 150,
                         density: float = 4e4, target_depth: float = 0.005,
                         max_angle: float = 10.0, max_shift: float = 0.02,
                         model: ForwardModel | None = None, source: str = "",
                         peak_of: str = "deformation") -> SparseCase:
    """Make one synthetic sparse-data case on a body.

    Args:
        body: the generating body, with zones fixed, loaded (posterior, where the
            contacts act) and matching (anterior, what the camera sees).
        material: the generating material.
        seed: seed of the random generator (the case is a function of it).
        coverage: band (low, high) of the fraction of the matching area seen.
        noise: Gaussian noise per coordinate (m).
        misalign: apply a random rigid misalignment to the cloud and targets.
        n_patches: contact patches (1-3 drawn at random when None).
        peak: band of the peak displacement (m), see ``peak_of``.
        peak_of: ``"deformation"`` (default): the peak of the displacement once
            the body's best rigid motion is removed; ``"displacement"``: of the
            displacement itself. A contact on the hidden face of an organ held
            by a small fixed zone mostly swings it about that zone (on the
            phantom the deformation is a third of the displacement), which the
            rigid stage takes out: the band is meant for what it cannot.
        n_targets: number of interior targets.
        density: cloud points per square metre of the seen surface (4e4: one per
            5 x 5 mm, a few hundred points, as in the Sparse Data Challenge).
        target_depth: minimal distance of a target to the surface (m).
        max_angle, max_shift: bounds of the misalignment (degrees, m).
        model: an existing forward model of ``body`` and ``material`` to reuse.
        source: a label of the generating mesh, kept in the metadata.
    """
    t0 = time.perf_counter()
    lo, hi = coverage
    if not 0 < lo <= hi <= 1:
        raise ValueError(f"coverage must be a band 0 < low <= high <= 1, got {coverage}")
    if noise < 0 or not 0 < peak[0] <= peak[1]:
        raise ValueError("noise must be >= 0 and peak a positive band")
    if peak_of not in ("deformation", "displacement"):
        raise ValueError(f"peak_of must be 'deformation' or 'displacement', got {peak_of!r}")
    for z in ("fixed", "loaded", "matching"):
        if z not in body.zones:
            raise ValueError(f"the generating body needs a {z} zone")
    rng = np.random.default_rng(seed)
    tets = input_tetrahedra(body)
    P = body.input_points
    model = model if model is not None else ForwardModel(body, material)
    control = Control(body, "l2")
    n_patches = int(rng.integers(1, 4)) if n_patches is None else int(n_patches)
    c, patches = contact_traction(body, control, tets, rng, n_patches)
    target_peak = rng.uniform(*peak)

    # scale the load to the peak (exact for a linear model and the plain peak; a few
    # secant steps otherwise)
    def measure(scale):
        model.solve(control.load(scale * c))
        return _peak(body, model, peak_of)

    s = target_peak / measure(1.0)
    s_prev, p_prev = 0.0, 0.0
    for _ in range(20):
        p = measure(s)
        if abs(p - target_peak) <= 1e-3 * target_peak:
            break
        s_new = s + (target_peak - p) * (s - s_prev) / (p - p_prev)
        s_prev, p_prev, s = s, p, max(s_new, 0.5 * s)
    c = s * c
    u = body.to_input_order(model.u.x.array.reshape(-1, 3))
    X = P + u

    # the seen patch of the deformed matching surface, and the cloud on it
    tris = body.zones["matching"].triangles
    frac = rng.uniform(lo, hi)
    patch = connected_patch(X, tris, frac, rng)
    a = triangle_areas(X, tris)
    seen = float(a[patch].sum() / a.sum())
    m = max(10, int(round(density * a[patch].sum())))
    cloud = sample_on_triangles(X, tris[patch], m, rng)
    if noise > 0:
        cloud = cloud + rng.normal(0.0, noise, cloud.shape)

    # interior targets and their true positions
    targets = interior_points(P, tets, n_targets, rng, target_depth)
    moved = TargetInterpolator(body, targets).positions(u)
    T = random_rigid(rng, P.mean(axis=0), max_angle, max_shift) if misalign else np.eye(4)
    meta = {
        "seed": int(seed), "coverage_band": [float(lo), float(hi)], "coverage_drawn": float(frac),
        "n_patches": n_patches, "patches": patches, "peak": float(target_peak), "peak_of": peak_of,
        "peak_displacement": float(np.linalg.norm(u, axis=1).max()),
        "material": type(material).__name__,
        "material_parameters": {k: float(v) for k, v in vars(material).items()
                                if isinstance(v, (int, float))},
        "source": source, "n_nodes": int(body.n_input), "n_points": int(m),
        "resultant_force": control.resultant(c).tolist(), "misaligned": bool(misalign),
        "target_depth": float(target_depth), "time": time.perf_counter() - t0,
    }
    return SparseCase(cloud=apply_transform(T, cloud), targets=targets,
                      targets_true=apply_transform(T, moved), misalignment=T,
                      noise=float(noise), coverage=seen, metadata=meta)


__all__ = ["COVERAGE_BANDS", "SparseCase", "connected_patch", "generate_sparse_case",
           "input_tetrahedra", "interior_points", "random_rigid", "sample_on_triangles"]
