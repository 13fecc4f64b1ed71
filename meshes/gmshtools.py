"""Small helpers shared by the mesh scripts of this folder (gmsh 4.8 to 4.13).

* ``GmshSession``: a fresh gmsh model that works whether or not the caller
  already initialised gmsh, and leaves a caller's session as it found it.
* ``write_msh``: MSH 4.1 ASCII, only the elements of physical groups.
* ``add_physical_groups``: groups with names, through the 4.8 API
  (``addPhysicalGroup(dim, tags, tag)`` then ``setPhysicalName``).
* ``tet_quality`` and ``describe``: what the scripts print.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import gmsh
import numpy as np

#: Options every script sets: reproducible, linear, quiet but for warnings.
BASE_OPTIONS: dict[str, float] = {
    "General.Terminal": 1,
    "General.Verbosity": 2,  # warnings and errors only
    "General.NumThreads": 1,  # one thread: the same mesh on every run
    "Mesh.RandomSeed": 1,
    "Mesh.ElementOrder": 1,
    # Sizes come from Mesh.MeshSizeMax only: OCC points otherwise carry a
    # default size (about a tenth of the model) that caps coarse meshes.
    "Mesh.MeshSizeFromPoints": 0,
    "Mesh.MshFileVersion": 4.1,
    "Mesh.Binary": 0,
    "Mesh.SaveAll": 0,  # write only elements that belong to physical groups
}


#: sessions of this module now open (gmsh < 4.10 cannot be asked whether it runs)
_open_sessions = 0


def gmsh_is_initialized() -> bool:
    """Tell whether the gmsh API is initialised in this process.

    Returns:
        True between ``gmsh.initialize()`` and ``gmsh.finalize()``. gmsh 4.8
        (Debian 12) has no such query, and reading an option to find out reads
        freed memory after a ``finalize()`` (gmsh then sometimes exits the
        process): there, only the sessions of `GmshSession` are known, so a
        caller's own gmsh work must be inside one.
    """
    if hasattr(gmsh, "isInitialized"):  # gmsh >= 4.10
        return bool(gmsh.isInitialized())
    return _open_sessions > 0


class GmshSession:
    """Context manager giving a fresh gmsh model; safe to repeat or nest.

    It initialises gmsh only if nobody has, and then finalises it on exit.
    If gmsh is already running (a test, a caller's own session), it adds its
    own model and, on exit, removes it and restores the caller's current
    model and the options it changed.

    Args:
        name: Name of the model to create.
        options: gmsh numeric options to set for the session.
    """

    def __init__(self, name: str, options: Mapping[str, float]) -> None:
        self.name = name
        self.options = dict(options)
        self.owner = False
        self._saved: dict[str, float] = {}
        self._previous_model = ""

    def __enter__(self) -> GmshSession:
        global _open_sessions
        self.owner = not gmsh_is_initialized()
        if self.owner:
            # No config files: a user's gmshrc must not change the mesh.
            gmsh.initialize(readConfigFiles=False)
        else:
            self._previous_model = gmsh.model.getCurrent()
            self._saved = {k: gmsh.option.getNumber(k) for k in self.options}
        for key, value in self.options.items():
            gmsh.option.setNumber(key, value)
        gmsh.model.add(self.name)
        _open_sessions += 1
        return self

    def __exit__(self, *exc: object) -> None:
        global _open_sessions
        _open_sessions -= 1
        if self.owner:
            gmsh.finalize()
            return
        gmsh.model.remove()
        if self._previous_model:
            gmsh.model.setCurrent(self._previous_model)
        for key, value in self._saved.items():
            gmsh.option.setNumber(key, value)


def add_physical_groups(groups: Mapping[str, tuple[int, int]],
                        entities: Mapping[str, Sequence[int]]) -> None:
    """Create named physical groups.

    Args:
        groups: Group name -> (dimension, physical tag).
        entities: Group name -> tags of the model entities in the group.

    Raises:
        RuntimeError: If a group would be empty.
    """
    for name, (dim, tag) in groups.items():
        tags = sorted(entities[name])
        if not tags:
            raise RuntimeError(f"physical group {name!r} would be empty")
        gmsh.model.addPhysicalGroup(dim, tags, tag)
        gmsh.model.setPhysicalName(dim, tag, name)


def mesh_and_write(groups: Mapping[str, tuple[int, int]],
                   entities: Mapping[str, Sequence[int]], output: str,
                   verbose: bool = False) -> str:
    """Name the groups, mesh in 3-D, write the file and, if asked, describe it.

    Returns:
        ``output``.
    """
    add_physical_groups(groups, entities)
    gmsh.model.mesh.generate(3)
    write_msh(output)
    if verbose:
        print(describe(groups))
    return output


def write_msh(path: str) -> None:
    """Write the current mesh as MSH 4.1 ASCII, physical groups only.

    The options are set again here because a caller may have changed them
    between the session start and the write.

    Args:
        path: Output file path.
    """
    gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
    gmsh.option.setNumber("Mesh.Binary", 0)
    gmsh.option.setNumber("Mesh.SaveAll", 0)
    gmsh.write(path)


def tet_quality() -> dict[str, float]:
    """Min and mean SICN and gamma of the tetrahedra of the current mesh.

    With gmsh >= 4.9 both come from ``getElementQualities``. gmsh 4.8 lacks
    it, so ``tet_measures`` computes them with gmsh's definitions (checked
    to agree with gmsh 4.13 to 1e-14).

    Returns:
        Keys ``sicn_min``, ``sicn_mean``, ``gamma_min``, ``gamma_mean``.
    """
    tet_tags, tet_nodes = gmsh.model.mesh.getElementsByType(4)
    if hasattr(gmsh.model.mesh, "getElementQualities"):
        sicn = np.asarray(gmsh.model.mesh.getElementQualities(tet_tags, "minSICN"))
        gamma = np.asarray(gmsh.model.mesh.getElementQualities(tet_tags, "gamma"))
    else:
        node_tags, coords, _ = gmsh.model.mesh.getNodes()
        index = np.zeros(int(np.max(node_tags)) + 1, dtype=int)
        index[np.asarray(node_tags, dtype=int)] = np.arange(len(node_tags))
        points = np.asarray(coords, dtype=float).reshape(-1, 3)
        sicn, gamma = tet_measures(points[index[np.asarray(tet_nodes, dtype=int)].reshape(-1, 4)])
    return {"sicn_min": float(sicn.min()), "sicn_mean": float(sicn.mean()),
            "gamma_min": float(gamma.min()), "gamma_mean": float(gamma.mean())}


# Edge vectors (columns) of the regular tetrahedron with unit edges: SICN
# compares each element with it.
_REGULAR = np.array([[1.0, 0.5, 0.5],
                     [0.0, math.sqrt(3) / 2, math.sqrt(3) / 6],
                     [0.0, 0.0, math.sqrt(2 / 3)]])


def tet_measures(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SICN and gamma of linear tetrahedra, as gmsh defines them.

    SICN is the signed inverse condition number (Frobenius norm) of the
    Jacobian relative to the regular tetrahedron; gamma is 3 * inradius /
    circumradius. Both are 1 for a regular tetrahedron and 0 for a flat one.

    Args:
        corners: Array (n, 4, 3) of corner coordinates.

    Returns:
        Arrays (n,) of SICN and gamma.
    """
    jac = np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1))  # edges 01, 02, 03
    shape = jac @ np.linalg.inv(_REGULAR)
    kappa = (np.linalg.norm(shape, axis=(1, 2))
             * np.linalg.norm(np.linalg.inv(shape), axis=(1, 2)) / 3)
    det = np.linalg.det(jac)
    sicn = np.sign(det) / kappa

    def length(i: int, j: int) -> np.ndarray:
        return np.linalg.norm(corners[:, j] - corners[:, i], axis=1)

    volume = np.abs(det) / 6
    area = sum(np.linalg.norm(np.cross(corners[:, b] - corners[:, a],
                                       corners[:, c] - corners[:, a]), axis=1) / 2
               for a, b, c in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)))
    # Circumradius from the products of opposite edges (a generalised Heron).
    p, q, r = length(0, 1) * length(2, 3), length(0, 2) * length(1, 3), length(0, 3) * length(1, 2)
    heron = (p + q + r) * (p + q - r) * (p - q + r) * (-p + q + r)
    circumradius = np.sqrt(np.clip(heron, 0, None)) / (24 * volume)
    gamma = 3 * (3 * volume / area) / circumradius
    return sicn, gamma


def describe(groups: Mapping[str, tuple[int, int]]) -> str:
    """Summarise the current mesh: counts, bounding box, groups, quality.

    Args:
        groups: Group name -> (dimension, physical tag).

    Returns:
        A few human-readable lines.
    """
    node_tags, coords, _ = gmsh.model.mesh.getNodes()
    axes = (("x", coords[0::3]), ("y", coords[1::3]), ("z", coords[2::3]))
    # Count the nodes the saved elements use: the model may hold a few more,
    # on curves or points outside every physical group.
    used: set[int] = set()
    for dim, tag in gmsh.model.getPhysicalGroups():
        for ent in gmsh.model.getEntitiesForPhysicalGroup(dim, tag):
            for nodes in gmsh.model.mesh.getElements(dim, ent)[2]:
                used.update(int(n) for n in nodes)
    lines = [f"nodes {len(used)}, "
             f"tetrahedra {len(gmsh.model.mesh.getElementsByType(4)[0])}",
             "bounding box: " + ", ".join(
                 f"{a} [{min(v):.4f}, {max(v):.4f}] ({max(v) - min(v):.4f})" for a, v in axes)]
    points = np.asarray(coords, dtype=float).reshape(-1, 3)
    index = {int(t): i for i, t in enumerate(node_tags)}
    for name, (dim, tag) in groups.items():
        count, size = 0, 0.0
        for ent in gmsh.model.getEntitiesForPhysicalGroup(dim, tag):
            # Linear elements only: triangles (type 2) and tetrahedra (type 4).
            _, nodes = gmsh.model.mesh.getElementsByType(2 if dim == 2 else 4, ent)
            corners = points[[index[int(n)] for n in nodes]].reshape(-1, dim + 1, 3)
            edges = corners[:, 1:] - corners[:, :1]
            if dim == 2:
                size += float(np.linalg.norm(np.cross(edges[:, 0], edges[:, 1]), axis=1).sum() / 2)
            else:
                size += float(np.abs(np.linalg.det(edges)).sum() / 6)
            count += len(corners)
        what = "volume" if dim == 3 else "area"
        lines.append(f"  {name:9s} dim {dim} tag {tag}: {count:6d} elements, {what} {size:.6g}")
    q = tet_quality()
    lines.append(f"quality: SICN min {q['sicn_min']:.3f} mean {q['sicn_mean']:.3f}; "
                 f"gamma min {q['gamma_min']:.3f} mean {q['gamma_mean']:.3f}")
    return "\n".join(lines)
