"""The one place that knows how dolfinx 0.5 and 0.9 (and 0.10 where cheap) differ.

Every helper tests for a feature (``hasattr``), never a version string, so that a
dolfinx between or after the two Debian releases works where its API allows.
"""

from __future__ import annotations

import inspect

import numpy as np
import ufl
from dolfinx import fem, mesh

try:  # petsc4py is always there with python3-dolfinx, but keep the import local to it
    from petsc4py import PETSc
except ImportError:  # pragma: no cover
    PETSc = None

#: The scalar type (numpy scalar class) of the PETSc build dolfinx runs on.
scalar_type = PETSc.ScalarType if PETSc is not None else np.float64


def coordinate_element(cell: str = "tetrahedron", gdim: int = 3):
    """The UFL mesh (P1 vector coordinate element) that `create_mesh` wants."""
    if hasattr(ufl, "VectorElement"):  # ufl <= 2023.1 (dolfinx 0.5-0.6)
        return ufl.Mesh(ufl.VectorElement("Lagrange", cell, 1, dim=gdim))
    import basix.ufl

    return ufl.Mesh(basix.ufl.element("Lagrange", cell, 1, shape=(gdim,)))


def vector_space(msh: mesh.Mesh, degree: int = 1) -> fem.FunctionSpace:
    """A continuous Lagrange vector function space of the mesh's geometric dimension."""
    gdim = msh.geometry.dim
    if hasattr(fem, "functionspace"):  # dolfinx >= 0.7
        return fem.functionspace(msh, ("Lagrange", degree, (gdim,)))
    return fem.VectorFunctionSpace(msh, ("Lagrange", degree))


def petsc_vec(u: fem.Function):
    """The PETSc vector that shares its memory with a Function's dofs."""
    x = u.x
    if hasattr(x, "petsc_vec"):  # dolfinx >= 0.8
        return x.petsc_vec
    return u.vector


def form(a, jit_options: dict | None = None, form_compiler_options: dict | None = None):
    """Compile a UFL form, whatever the options' keyword is called here."""
    params = inspect.signature(fem.form).parameters
    kwargs = {}
    if "jit_options" in params:
        kwargs["jit_options"] = jit_options or {}
        kwargs["form_compiler_options"] = form_compiler_options or {}
    else:  # dolfinx 0.5
        kwargs["jit_params"] = jit_options or {}
        kwargs["form_compiler_params"] = form_compiler_options or {}
    return fem.form(a, **kwargs)


def geometry_dofmap(msh: mesh.Mesh) -> np.ndarray:
    """Geometry node indices of each cell as a (num_cells, nodes_per_cell) array."""
    dm = msh.geometry.dofmap
    if isinstance(dm, np.ndarray):  # dolfinx >= 0.7
        return dm
    if hasattr(dm, "array"):  # AdjacencyList (dolfinx 0.5-0.6)
        n = dm.num_nodes
        return dm.array.reshape(n, -1)
    return np.asarray(dm[0]) if isinstance(dm, (list, tuple)) else np.asarray(dm)


def dofmap_list(V: fem.FunctionSpace) -> np.ndarray:
    """Block dofs of each cell as a (num_cells, dofs_per_cell) array."""
    dl = V.dofmap.list
    if isinstance(dl, np.ndarray):
        return dl
    return dl.array.reshape(dl.num_nodes, -1)


def entities_to_geometry(msh: mesh.Mesh, dim: int, entities: np.ndarray) -> np.ndarray:
    """Geometry node indices of mesh entities, shape (num_entities, nodes_per_entity)."""
    entities = np.asarray(entities, dtype=np.int32)
    if hasattr(mesh, "entities_to_geometry"):  # dolfinx >= 0.8
        return np.asarray(mesh.entities_to_geometry(msh, dim, entities, False))
    from dolfinx import cpp

    cpp_mesh = getattr(msh, "_cpp_object", getattr(msh, "_mesh", msh))  # 0.5 names it _mesh
    return np.asarray(cpp.mesh.entities_to_geometry(cpp_mesh, dim, entities, False))


def create_mesh(comm, cells: np.ndarray, points: np.ndarray) -> mesh.Mesh:
    """A distributed P1 tetrahedral mesh from cells and points given on rank 0."""
    domain = coordinate_element("tetrahedron", points.shape[1])
    cells, points = cells.astype(np.int64), points.astype(np.float64)
    # by name: the element is "domain" (0.5) or "e" (0.9, where 0.10 moves it before x)
    params = inspect.signature(mesh.create_mesh).parameters
    name = next((n for n in ("domain", "e") if n in params), None)
    if name is None or "cells" not in params or "x" not in params:
        return mesh.create_mesh(comm, cells, points, domain)
    return mesh.create_mesh(comm, cells=cells, x=points, **{name: domain})


def write_meshtags(xdmf, tags, msh: mesh.Mesh) -> None:
    """XDMFFile.write_meshtags, which takes the geometry from dolfinx 0.7 on."""
    try:
        xdmf.write_meshtags(tags, msh.geometry)
    except TypeError:  # dolfinx 0.5-0.6
        xdmf.write_meshtags(tags)


def ghost_update_forward(v) -> None:
    """Scatter owned values of a PETSc ghosted vector to its ghosts."""
    v.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)


def ghost_update_reverse(v) -> None:
    """Accumulate ghost contributions of a PETSc ghosted vector onto their owners."""
    v.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)


def bounding_box_tree(msh: mesh.Mesh, dim: int, entities: np.ndarray):
    """A bounding box tree of mesh entities (``bb_tree`` from 0.8, a class before)."""
    from dolfinx import geometry

    entities = np.asarray(entities, dtype=np.int32)
    if hasattr(geometry, "bb_tree"):  # dolfinx >= 0.8
        return geometry.bb_tree(msh, dim, entities=entities)  # (keyword-only in 0.10)
    return geometry.BoundingBoxTree(msh, dim, entities)


def point_collisions(tree, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leaf boxes of a tree that contain each point, as CSR (offsets, entities).

    ``compute_collisions_points`` from dolfinx 0.8, ``compute_collisions`` before.
    """
    from dolfinx import geometry

    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if hasattr(geometry, "compute_collisions_points"):
        adj = geometry.compute_collisions_points(tree, points)
    else:
        adj = geometry.compute_collisions(tree, points)
    return np.asarray(adj.offsets, dtype=np.int64), np.asarray(adj.array, dtype=np.int64)
