"""Zones of the boundary: where the body is fixed, loaded and observed.

A zone is resolved, in the node numbering of the input file, to a set of nodes and
the set of boundary triangles whose three nodes are all in it. It can be given as

* a gmsh physical group (its name, or its integer tag),
* an array or a ``.npy``/``.txt`` file of node indices (1-D, 0-based positions in
  the file's node order), or a boolean (or 0/1) mask over the nodes,
* an array or a file of surface triangles (``k x 3`` node indices),
* a geometric selector: `Box`, `Ball`, `NormalCone`, or an intersection of them
  (``Box(...) & NormalCone(...)``), applied to the boundary triangles.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .pointcloud import _SPLIT, _is_number  # (the clouds' text format)

ZONE_NAMES = ("fixed", "loaded", "matching")


class ZoneError(ValueError):
    """A zone that cannot be resolved on the given mesh."""


@dataclass(frozen=True)
class Zone:
    """A resolved zone, in input node numbering.

    Attributes:
        nodes: sorted input node indices of the zone.
        triangles: (k, 3) input node indices of its boundary triangles.
    """

    nodes: np.ndarray
    triangles: np.ndarray


class Selector:
    """A geometric rule choosing boundary triangles; combine with ``&``."""

    def select(self, points: np.ndarray, triangles: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Boolean mask over ``triangles`` (input node triples with outward unit normals)."""
        raise NotImplementedError

    def __and__(self, other: Selector) -> Selector:
        return _And(self, other)


@dataclass(frozen=True)
class _And(Selector):
    a: Selector
    b: Selector

    def select(self, points, triangles, normals):
        return self.a.select(points, triangles, normals) & self.b.select(points, triangles, normals)


class _Region(Selector):
    """Boundary triangles whose three nodes lie in a region of space."""

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask over the nodes."""
        raise NotImplementedError

    def select(self, points, triangles, normals):
        return self.inside(points)[triangles].all(axis=1)


@dataclass(frozen=True)
class Box(_Region):
    """Boundary triangles whose three nodes lie in the box ``lower <= x <= upper``."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def inside(self, points):
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
            raise ZoneError(f"Box needs 3 lower bounds below 3 upper bounds, got {lo}, {hi}")
        return np.all((points >= lo) & (points <= hi), axis=1)


@dataclass(frozen=True)
class Ball(_Region):
    """Boundary triangles whose three nodes lie within ``radius`` of ``center``."""

    center: tuple[float, float, float]
    radius: float

    def inside(self, points):
        if not self.radius > 0:
            raise ZoneError(f"Ball radius must be positive, got {self.radius}")
        return np.linalg.norm(points - np.asarray(self.center, float), axis=1) <= self.radius


@dataclass(frozen=True)
class NormalCone(Selector):
    """Boundary triangles whose outward normal is within ``angle`` degrees of ``direction``."""

    direction: tuple[float, float, float]
    angle: float

    def select(self, points, triangles, normals):
        d = np.asarray(self.direction, float)
        if d.shape != (3,) or not np.linalg.norm(d) > 0:
            raise ZoneError(f"NormalCone direction must be a non-zero 3-vector, got {d}")
        if not 0 <= self.angle <= 180:
            raise ZoneError(f"NormalCone angle must be in [0, 180] degrees, got {self.angle}")
        d = d / np.linalg.norm(d)
        return normals @ d >= np.cos(np.radians(self.angle)) - 1e-12


def boundary_triangles(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary faces of a tetrahedral mesh, outward oriented.

    Returns:
        (triangles, opposite): the (k, 3) node triples, ordered so that their normal
        (right-hand rule) points out of the body, and the node of the tetrahedron
        opposite each face.
    """
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    opposite = tets.reshape(-1)  # face i of a tet is opposite its node i
    keys = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.reshape(-1)] == 1
    return faces[once], opposite[once]


def outward_normals(points: np.ndarray, triangles: np.ndarray, opposite: np.ndarray) -> np.ndarray:
    """Unit normals of triangles, flipped where needed to point away from ``opposite``."""
    p0, p1, p2 = (points[triangles[:, i]] for i in range(3))
    n = np.cross(p1 - p0, p2 - p0)
    flip = np.einsum("ij,ij->i", n, points[opposite] - p0) > 0
    n[flip] *= -1
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def triangle_keys(triangles: np.ndarray, n_nodes: int) -> np.ndarray:
    """An integer key per triangle, independent of the order of its nodes."""
    t = np.sort(np.asarray(triangles, dtype=np.int64), axis=1)
    if n_nodes >= 2**21:
        raise ZoneError(f"meshes with {n_nodes} >= 2**21 nodes are not supported")
    return (t[:, 0] << 42) | (t[:, 1] << 21) | t[:, 2]


def _load_array(spec: str, name: str) -> np.ndarray:
    """Indices from a .npy or text file (0-based positions in the mesh file's node order:
    spaces, commas or semicolons between them, # comments and a header line let be)."""
    try:
        if spec.endswith(".npy"):
            return np.load(spec)
        rows = []
        with open(spec, encoding="utf-8-sig") as f:
            for line in f:
                s = line.split("#", 1)[0].strip()
                if s:
                    rows.append([t for t in _SPLIT.split(s) if t])
        if rows and not all(_is_number(t) for t in rows[0]):
            rows = rows[1:]  # a header
        widths = {len(r) for r in rows}
        if len(widths) > 1:
            raise ValueError(f"rows of {sorted(widths)} values")
        data = np.array([[float(t) for t in r] for r in rows], dtype=float)
        # one column, or one line (as numpy's loadtxt reads them): node indices
        return data.ravel() if data.ndim == 2 and 1 in data.shape else data
    except (OSError, ValueError) as e:
        raise ZoneError(f"{name} zone: cannot read {spec} as node indices or triangles ({e})"
                        ) from None


def _refuse_one_based(name: str, arr: np.ndarray, bnd: np.ndarray, n: int) -> None:
    """Refuse triangles that are faces of the mesh only 1-based (gmsh's node numbers).

    (Node lists cannot be told apart so: gmsh numbers a surface's nodes in runs, so
    that a 1-based list read 0-based is mostly the same surface's nodes.)
    """
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.size == 0 or arr.min() < 1:
        return
    faces = triangle_keys(bnd, n)
    if (not np.isin(triangle_keys(arr, n), faces).all()
            and np.isin(triangle_keys(arr - 1, n), faces).all()):
        raise ZoneError(
            f"{name} zone: its triangles are boundary faces of the mesh only when read as "
            "1-based: the indices look 1-based (gmsh's node numbers?); they are 0-based "
            "positions in the mesh file's node order here (subtract 1)")


def resolve_zone(
    name: str,
    spec,
    points: np.ndarray,
    tets: np.ndarray,
    groups: dict[str, np.ndarray],
    group_tags: dict[int, str],
) -> Zone:
    """Resolve a user's zone specification on a mesh in input numbering.

    Args:
        name: what the zone is for (used in error messages).
        spec: see the module docstring.
        points: (n, 3) input node coordinates.
        tets: (c, 4) input tetrahedra.
        groups: physical surface groups of the file, name -> (k, 3) triangles.
        group_tags: physical tag -> group name.

    Raises:
        ZoneError: on an unknown group, out-of-range indices, triangles that are
            not on the boundary, or an empty zone.
    """
    n = len(points)
    bnd, opposite = boundary_triangles(tets)
    if isinstance(spec, Selector):
        mask = spec.select(points, bnd, outward_normals(points, bnd, opposite))
        tris = bnd[mask]
        nodes = np.unique(tris)
    else:
        if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
            if int(spec) not in group_tags:
                raise ZoneError(f"{name} zone: no physical group with tag {spec}; "
                                f"the file has {sorted(group_tags)}")
            spec = group_tags[int(spec)]
        if isinstance(spec, (str, os.PathLike)):
            spec = os.fspath(spec)
            if spec in groups:
                arr = groups[spec]
            elif os.path.isfile(spec):
                arr = _load_array(spec, name)
            else:
                raise ZoneError(f"{name} zone: {spec!r} is neither a physical group of the mesh "
                                f"({sorted(groups) or 'none'}) nor an existing file")
        else:
            arr = np.asarray(spec)
        arr = np.asarray(arr)
        if arr.dtype == bool:  # a mask over the nodes
            if arr.shape != (n,):
                raise ZoneError(f"{name} zone: a boolean mask needs one value per node ({n}), "
                                f"got shape {arr.shape}")
            arr = np.flatnonzero(arr)
        if arr.size and (not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))):
            raise ZoneError(f"{name} zone: node indices must be integers")
        arr = arr.astype(np.int64)
        if arr.ndim == 1 and arr.size > 2 and np.isin(arr, (0, 1)).all():
            # 0/1 values: a mask written as numbers (a node list would repeat itself)
            if arr.size != n:
                raise ZoneError(f"{name} zone: {arr.size} values of 0 or 1 make a mask of "
                                f"another mesh: this one has {n} nodes")
            arr = np.flatnonzero(arr)
        if arr.size and (arr.min() < 0 or arr.max() >= n):
            hint = (" (1-based, as gmsh numbers nodes? Indices are 0-based positions in "
                    "the file's node order here: subtract 1)"
                    if arr.min() >= 1 and arr.max() == n else "")
            raise ZoneError(f"{name} zone: node indices must be in [0, {n}), "
                            f"got [{arr.min()}, {arr.max()}]{hint}")
        _refuse_one_based(name, arr, bnd, n)
        if arr.ndim == 1:
            nodes = np.unique(arr)
            inside = np.zeros(n, bool)
            inside[nodes] = True
            tris = bnd[inside[bnd].all(axis=1)]
        elif arr.ndim == 2 and arr.shape[1] == 3:
            keys = triangle_keys(arr, n)
            on_boundary = np.isin(keys, triangle_keys(bnd, n))
            if not on_boundary.all():
                raise ZoneError(f"{name} zone: {np.count_nonzero(~on_boundary)} of {len(arr)} "
                                "triangles are not boundary faces of the mesh")
            tris = bnd[np.isin(triangle_keys(bnd, n), keys)]
            nodes = np.unique(arr)
        else:
            raise ZoneError(f"{name} zone: expected node indices (1-D) or triangles (k x 3), "
                            f"got an array of shape {arr.shape}")
    if nodes.size == 0:
        raise ZoneError(f"{name} zone is empty")
    return Zone(nodes=nodes.astype(np.int64), triangles=tris.astype(np.int64))
