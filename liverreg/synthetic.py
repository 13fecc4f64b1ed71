"""Synthetic cases: sparse-data registration (a deformed organ seen partially, with its
true interior targets) and force tracking (a tool pulling over a sequence of frames).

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

Force sequences (`generate_force_sequence`, the held-out cases of
``benchmarks/force_sequences.py --held-out``) follow `SEQUENCE_RECIPE`, read off the
published sequences: a tool on the matching surface, its resultant spread evenly
over its nodes, sized to move it by a drawn distance at the first frame, then
growing, shrinking or let go while it turns; each frame solved from the last one's
equilibrium and seen as a fresh cloud on a patch around the tool.
"""

from __future__ import annotations

import json
import numbers
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import igl
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.transform import Rotation

from .checks import body_size, format_length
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
        path = Path(path)
        if not path.exists() and path.suffix != ".npz" and path.with_name(
                path.name + ".npz").exists():
            path = path.with_name(path.name + ".npz")  # as numpy's savez named it
        with np.load(path, allow_pickle=False) as f:
            return cls(cloud=f["cloud"], targets=f["targets"], targets_true=f["targets_true"],
                       misalignment=f["misalignment"], noise=float(f["noise"]),
                       coverage=float(f["coverage"]),
                       metadata=json.loads(str(f["metadata"])))


def input_tetrahedra(body: Body) -> np.ndarray:
    """The body's tetrahedra in input node numbering, (c, 4), on every rank.

    In dolfinx's serial cell order, not the file's (`Body.input_cells`): the seeded
    cases of ``benchmarks/sparse_registration.py`` were drawn from this order, so
    changing it would change them. On several ranks it is the order of the same mesh
    built on rank 0 alone: the partition's order (rank after rank) varies from run to
    run (SCOTCH's), and a seed would draw other targets each time.
    """
    from mpi4py import MPI

    from . import _compat
    from ._mpi import on_root

    if body.comm.size > 1:
        def serial():
            from .mesh import create_body

            return input_tetrahedra(create_body(body.input_points, body.input_cells,
                                                comm=MPI.COMM_SELF))
        return on_root(body.comm, serial)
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


def connected_patch(points, triangles, fraction, rng, seed_triangle: int | None = None
                    ) -> np.ndarray:
    """Indices of a connected set of triangles covering ``fraction`` of the area.

    Grown from ``seed_triangle`` (a random one, by area, when None) in order of
    distance along the surface (Dijkstra on the triangle adjacency graph, centroid
    to centroid).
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
    seed = rng.choice(len(triangles), p=a / a.sum()) if seed_triangle is None else seed_triangle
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
    raise ValueError(f"could not place {n} targets {format_length(depth)} deep in the volume: "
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


def vertex_normal_sums(points: np.ndarray, triangles: np.ndarray, normals: np.ndarray
                       ) -> np.ndarray:
    """(n, 3) area-weighted sums of the unit ``normals`` of ``triangles`` at each node."""
    vn = np.zeros((len(points), 3))
    weighted = normals * triangle_areas(points, triangles)[:, None]
    for k in range(3):
        np.add.at(vn, triangles[:, k], weighted)
    return vn


def _material_parameters(material: Material) -> dict:
    """The material's numeric parameters, for a case's metadata."""
    return {k: float(v) for k, v in vars(material).items() if isinstance(v, (int, float))}


def contact_traction(body: Body, control: Control, tets: np.ndarray, rng,
                     n_patches: int) -> tuple[np.ndarray, list[dict]]:
    """A smooth random contact traction on the loaded zone (unit scale), and its patches."""
    P = body.input_points
    bnd, opp = boundary_triangles(tets)
    normals = outward_normals(P, bnd, opp)
    loaded = np.isin(triangle_keys(bnd, body.n_input),
                     triangle_keys(body.zones["loaded"].triangles, body.n_input))
    vn = vertex_normal_sums(P, bnd[loaded], normals[loaded])  # of the loaded surface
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
        seed: seed of the random generator (the case is a function of it and of
            dolfinx's serial cell order, the same on any number of MPI ranks; another
            dolfinx release may order the cells, and so draw the case, otherwise).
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
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be finite and >= 0 (m), got {noise}")
    if np.shape(peak) != (2,) or not 0 < peak[0] <= peak[1] < np.inf:
        raise ValueError(f"peak must be a band (low, high), 0 < low <= high (m), got {peak!r}")
    if not (isinstance(seed, numbers.Integral) and seed >= 0):
        raise ValueError(f"seed must be an integer >= 0 (a case is a function of it), got "
                         f"{seed!r}")
    if int(n_targets) < 1 or not density > 0:
        raise ValueError(f"n_targets must be >= 1 and density > 0, got {n_targets}, {density}")
    # lengths in metres: a band or noise of the body's own size is another unit's
    size = body_size(body.input_points)
    if peak[1] > size or noise > 0.1 * size:
        raise ValueError(f"peak {peak!r} and noise {noise!r} are in metres; the body is "
                         f"{format_length(size)} across: a peak beyond it or a noise over "
                         "a tenth of it is no deformation or noise of this organ")
    if peak_of not in ("deformation", "displacement"):
        raise ValueError(f"peak_of must be 'deformation' or 'displacement', got {peak_of!r}")
    for z in ("fixed", "loaded", "matching"):
        if z not in body.zones:
            raise ValueError(f"the generating body needs a {z} zone")
    rng = np.random.default_rng(seed)
    tets = input_tetrahedra(body)
    P = body.input_points
    own = model is None
    if not own and (model.body is not body or model.material != material):
        raise ValueError(f"model is of {model.material} on its body; the case is asked of "
                         f"{material} on this one: give the model of this body and material")
    model = ForwardModel(body, material) if own else model
    try:
        control = Control(body, "l2")
        n_patches = int(rng.integers(1, 4)) if n_patches is None else int(n_patches)
        if n_patches < 1:
            raise ValueError(f"n_patches must be >= 1, got {n_patches}")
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
            if abs(p - target_peak) <= 1e-3 * target_peak or p == p_prev:
                break  # (at the peak sought, or no secant to take)
            s_new = s + (target_peak - p) * (s - s_prev) / (p - p_prev)
            s_prev, p_prev, s = s, p, max(s_new, 0.5 * s)
        else:
            measure(s)  # the state of the last scale, which the case is made of
        c = s * c
        u = body.to_input_order(model.u.x.array.reshape(-1, 3))
        X = P + u

        # the seen patch of the deformed matching surface, and the cloud on it
        tris = body.zones["matching"].triangles
        frac = rng.uniform(lo, hi)
        patch = connected_patch(X, tris, frac, rng)
        a = triangle_areas(X, tris)
        seen = float(a[patch].sum() / a.sum())
        if seen > hi and len(patch) > 1 and (seen - a[patch[-1]] / a.sum()) >= lo:
            # the triangle that reached the drawn fraction took the patch past the band
            patch = patch[:-1]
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
            "seed": int(seed), "coverage_band": [float(lo), float(hi)],
            "coverage_drawn": float(frac), "n_patches": n_patches, "patches": patches,
            "peak": float(target_peak), "peak_of": peak_of,
            "peak_displacement": float(np.linalg.norm(u, axis=1).max()),
            "material": type(material).__name__,
            "material_parameters": _material_parameters(material),
            "source": source, "n_nodes": int(body.n_input), "n_points": int(m),
            "resultant_force": control.resultant(c).tolist(), "misaligned": bool(misalign),
            "target_depth": float(target_depth), "time": time.perf_counter() - t0,
        }
        return SparseCase(cloud=apply_transform(T, cloud), targets=targets,
                          targets_true=apply_transform(T, moved), misalignment=T,
                          noise=float(noise), coverage=seen, metadata=meta)
    finally:  # a model of its own goes with the call (ForwardModel.close)
        if own:
            model.close()


# -- synthetic force sequences (issue 6's held-out cases) ----------------------------
#: how the published neo-Hookean sequences were made, as far as their files tell
#: (mesh-default, s1-s5): a tool on 20-35 anterior nodes within 14-19 mm of a centre
#: 46-96 mm from the fixed zone, its resultant spread evenly over them (which
#: reproduces the published states to 1.4-2.6 %); at the first frame 1.5-2.7 N, moving
#: the tool by 26-61 mm, at 19-127 degrees from the outward normal; then growing
#: (x2.0), shrinking (x0.8), constant, or let go (to zero at the last frame), turning
#: by 0-53 degrees over the 50 frames; 500
#: points per frame, drawn afresh, on a patch of the deformed anterior surface around
#: the tool, without noise; the admissible zone of the reconstructing mesh its
#: anterior nodes within 1.4-1.8 times the tool's radius.
SEQUENCE_RECIPE = {"tool_radius": (0.014, 0.019), "fixed_clearance": 0.04,
                   "tool_displacement": (0.025, 0.06), "max_force": 6.0,
                   "angle": (0.0, 120.0), "growth": (0.6, 2.0),
                   "release": 0.2, "turn": (0.0, 50.0), "view": (0.2, 0.3), "points": 500,
                   "admissible": 1.5}
#: the Young's modulus of the published neo-Hookean sequences, which set
#: ``SEQUENCE_RECIPE["max_force"]``: at a modulus E the same deformations need E / 4500
#: times the force (stress is proportional to E at a given Poisson's ratio)
SEQUENCE_YOUNG = 4500.0


class ToolError(ValueError):
    """No tool of the recipe fits the mesh (too close to the fixed zone everywhere, or
    larger triangles than the tool): a property of the mesh, not of the seed."""


@dataclass
class ForceSequence:
    """A synthetic force-tracking sequence: a tool pulling on the matching surface.

    Attributes:
        clouds: (steps, m, 3) observed points of each frame.
        forces: (steps, 3) true resultant force of each frame (N).
        positions: (steps, n, 3) deformed node positions of the generating mesh.
        tool_nodes: input indices of the generating mesh's nodes the tool pulls.
        tool_centre: (3,) the tool's centre, in the reference configuration.
        tool_radius: the tool's radius (m).
        metadata: how it was made (seed, trajectory, recipe, material, ...).
    """

    clouds: np.ndarray
    forces: np.ndarray
    positions: np.ndarray
    tool_nodes: np.ndarray
    tool_centre: np.ndarray
    tool_radius: float
    metadata: dict = field(default_factory=dict)

    def save(self, folder: str | os.PathLike, admissible: np.ndarray | None = None,
             mesh_label: str = "remeshed") -> None:
        """Write the sequence in the layout of the published ones (``pointclouds/pcNN.txt``,
        ``true-forces.npy``, ``positions-default.npy``, ``tool-vertices-default.txt``),
        with ``forces-vertices-{mesh_label}.npy`` when ``admissible`` (the admissible
        nodes of a reconstructing mesh, `admissible_nodes`) is given, and
        ``metadata.json``."""
        from pathlib import Path

        d = Path(folder)
        (d / "pointclouds").mkdir(parents=True, exist_ok=True)
        for k, c in enumerate(self.clouds):
            np.savetxt(d / "pointclouds" / f"pc{k:02d}.txt", c)
        np.save(d / "true-forces.npy", self.forces)
        np.save(d / "positions-default.npy", self.positions)
        np.savetxt(d / "tool-vertices-default.txt", self.tool_nodes, fmt="%d")
        if admissible is not None:
            np.save(d / f"forces-vertices-{mesh_label}.npy", np.asarray(admissible, np.int64))
        (d / "metadata.json").write_text(json.dumps(self.metadata, indent=1))


def _vertex_normals(points: np.ndarray, tets: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Area-weighted outward normals of the boundary at ``nodes`` (unit, (k, 3))."""
    bnd, opp = boundary_triangles(tets)
    vn = vertex_normal_sums(points, bnd, outward_normals(points, bnd, opp))[nodes]
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def draw_tool(points: np.ndarray, matching: np.ndarray, fixed: np.ndarray, rng,
              radius: tuple[float, float] = SEQUENCE_RECIPE["tool_radius"],
              clearance: float = SEQUENCE_RECIPE["fixed_clearance"]
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """A tool on the matching surface: its nodes, centre and radius.

    Args:
        points: (n, 3) reference node positions; matching: (k, 3) the matching
            surface's triangles; fixed: the fixed nodes (input indices).
        rng: a numpy Generator.
        radius: band of the tool's radius (m).
        clearance: least distance of the tool's centre to the fixed nodes (m).

    Returns:
        (the matching nodes within the radius of the centre, the centre, the radius).
    """
    nodes = np.unique(matching)
    d_fixed = np.min(np.linalg.norm(points[nodes][:, None] - points[np.asarray(fixed)][None],
                                    axis=2), axis=1) if len(fixed) else np.full(len(nodes), np.inf)
    far = nodes[d_fixed >= clearance]
    if len(far) == 0:
        raise ToolError(f"no matching node is {format_length(clearance)} from the fixed zone")
    r = float(rng.uniform(*radius))
    for _ in range(100):
        centre = points[int(rng.choice(far))]
        tool = nodes[np.linalg.norm(points[nodes] - centre, axis=1) <= r]
        # the tool needs whole triangles to act on
        if np.isin(matching, tool).all(axis=1).sum() >= 2:
            return tool, centre, r
    raise ToolError(f"no tool of radius {format_length(r)} covers two matching triangles")


def admissible_nodes(points: np.ndarray, matching: np.ndarray, centre, radius: float
                     ) -> np.ndarray:
    """The matching nodes of a (reconstructing) mesh within ``radius`` of ``centre``."""
    nodes = np.unique(matching)
    return nodes[np.linalg.norm(points[nodes] - np.asarray(centre), axis=1) <= radius]


def force_trajectory(rng, steps: int, normal: np.ndarray, recipe: dict | None = None
                     ) -> tuple[np.ndarray, dict]:
    """(steps, 3) resultants of a tool pull, drawn by ``recipe`` (`SEQUENCE_RECIPE`),
    of unit magnitude at the first frame: at an angle to the outward ``normal``, growing or
    shrinking linearly, or let go (a quarter cosine to zero at the last frame), its
    direction turning at a constant rate about a random axis."""
    R = dict(SEQUENCE_RECIPE, **(recipe or {}))
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    angle = np.radians(rng.uniform(*R["angle"]))
    t = np.cross(normal, rng.normal(size=3))
    t /= np.linalg.norm(t)
    d0 = np.cos(angle) * normal + np.sin(angle) * t
    axis = np.cross(d0, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    turn = np.radians(rng.uniform(*R["turn"]))
    s = np.linspace(0.0, 1.0, steps)
    # (drawn whatever the count, so that a seed draws the same rest; a single frame is
    # no release)
    release = bool(rng.random() < R["release"]) and steps >= 2
    growth = 0.0 if release else float(rng.uniform(*R["growth"]))
    mag = np.cos(0.5 * np.pi * s) if release else 1.0 + (growth - 1.0) * s
    if release:
        mag[-1] = 0.0  # cos(pi/2) is 6e-17, not the zero a let-go tool gives
    dirs = Rotation.from_rotvec(np.outer(s * turn, axis)).apply(d0)
    meta = {"angle_to_normal_deg": float(np.degrees(angle)),
            "turn_deg": float(np.degrees(turn)), "release": release, "growth": growth}
    return mag[:, None] * dirs, meta


def generate_force_sequence(points: np.ndarray, tets: np.ndarray, fixed: np.ndarray,
                            matching: np.ndarray, material: Material, seed: int,
                            steps: int = 50, noise: float = 0.0, recipe: dict | None = None,
                            source: str = "", comm=None) -> ForceSequence:
    """Make a synthetic force-tracking sequence like the published ones.

    A tool (`draw_tool`) pulls with a resultant that follows `force_trajectory`,
    spread evenly over its nodes, scaled so that the first frame moves the tool's
    nodes by a drawn ``recipe["tool_displacement"]`` on average (the published
    sequences are alike in deformation, which is what makes a hyperelastic one hard,
    more than in force); each frame is solved from the last one's
    equilibrium; each frame's cloud is drawn afresh, uniform by area, on a patch of
    the deformed matching surface grown from the tool (a fraction ``recipe["view"]``
    of that surface's area), with Gaussian noise of ``noise`` per coordinate.

    Args:
        points, tets: the generating mesh (reference node positions, tetrahedra).
        fixed: its fixed nodes; matching: its matching triangles (input indices).
        material: the generating material.
        seed: the sequence is a function of it.
        steps: number of frames.
        noise: Gaussian noise per coordinate (m).
        recipe: overrides of `SEQUENCE_RECIPE`.
        source: a label of the generating mesh, kept in the metadata.
        comm: MPI communicator of the generating body (default COMM_WORLD).

    Raises:
        ConvergenceError: when a frame's forward solve fails (the drawn pull is
            beyond what the body sustains): draw another seed.
        ToolError: when no tool of the recipe fits the mesh (`draw_tool`).
        ValueError: when the first frame needs more than ``recipe["max_force"]``.
    """
    from mpi4py import MPI

    from .mesh import create_body

    t0 = time.perf_counter()
    R = dict(SEQUENCE_RECIPE, **(recipe or {}))
    if steps < 1 or not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"steps must be >= 1 and noise finite and >= 0, got {steps}, {noise}")
    rng = np.random.default_rng(seed)
    points, tets = np.asarray(points, float), np.asarray(tets, np.int64)
    matching = np.asarray(matching, np.int64)
    tool, centre, radius = draw_tool(points, matching, fixed, rng, R["tool_radius"],
                                     R["fixed_clearance"])
    body = create_body(points, tets, fixed=np.asarray(fixed), loaded=tool, matching=matching,
                       comm=comm or MPI.COMM_WORLD)
    control = Control(body, "nodal")
    normal = _vertex_normals(points, tets, control.nodes).sum(axis=0)
    forces, traj = force_trajectory(rng, steps, normal, R)
    model = ForwardModel(body, material)
    try:
        share = np.tile(1.0 / len(control.nodes), len(control.nodes))[:, None]

        def tool_move(scale):
            model.solve(control.load((scale * share * forces[0]).ravel()))
            u = body.to_input_order(model.u.x.array.reshape(-1, 3))
            return float(np.linalg.norm(u[tool].mean(axis=0)))

        # the first force's size, by secant steps from a linear guess
        target = float(rng.uniform(*R["tool_displacement"]))
        scale = 0.1 * target / tool_move(0.1)
        prev = (0.0, 0.0)
        for _ in range(30):
            if scale > R["max_force"]:
                raise ValueError(f"moving the tool by {format_length(target)} needs more than "
                                 f"{R['max_force']} N")
            move = tool_move(scale)
            if abs(move - target) <= 1e-3 * target or move == prev[1]:
                break  # (at the move sought, or no secant to take)
            new = scale + (target - move) * (scale - prev[0]) / (move - prev[1])
            prev, scale = (scale, move), float(np.clip(new, 0.5 * scale, 2.0 * scale))
        if scale > R["max_force"]:
            raise ValueError(f"moving the tool by {format_length(target)} needs more than "
                             f"{R['max_force']} N")
        forces = scale * forces
        traj["first_force_N"], traj["tool_displacement"] = float(scale), target
        tris = body.zones["matching"].triangles
        start = int(np.argmin(np.linalg.norm(points[tris].mean(axis=1) - centre, axis=1)))
        view = float(rng.uniform(*R["view"]))
        patch = connected_patch(points, tris, view, rng, seed_triangle=start)
        clouds, positions = [], []
        for f in forces:
            model.solve(control.load((share * f).ravel()))
            X = points + body.to_input_order(model.u.x.array.reshape(-1, 3))
            cloud = sample_on_triangles(X, tris[patch], int(R["points"]), rng)
            if noise > 0:
                cloud = cloud + rng.normal(0.0, noise, cloud.shape)
            clouds.append(cloud)
            positions.append(X)
        meta = {"seed": int(seed), "steps": int(steps), "noise": float(noise), "recipe": R,
                "trajectory": traj, "tool_nodes": int(len(tool)), "tool_radius": radius,
                "tool_centre": centre.tolist(), "view_fraction": view,
                "material": type(material).__name__,
                "material_parameters": _material_parameters(material),
                "source": source, "n_nodes": int(len(points)),
                "peak_displacement": float(max(np.linalg.norm(X - points, axis=1).max()
                                                for X in positions)),
                "time": time.perf_counter() - t0}
        return ForceSequence(clouds=np.array(clouds), forces=forces, positions=np.array(positions),
                             tool_nodes=tool, tool_centre=centre, tool_radius=radius,
                             metadata=meta)
    finally:  # a model of its own goes with the call (ForwardModel.close)
        model.close()


__all__ = ["COVERAGE_BANDS", "SEQUENCE_RECIPE", "SEQUENCE_YOUNG", "ForceSequence",
           "SparseCase", "ToolError", "admissible_nodes",
           "connected_patch", "draw_tool", "generate_force_sequence", "generate_sparse_case",
           "input_tetrahedra", "interior_points", "random_rigid", "sample_on_triangles"]
