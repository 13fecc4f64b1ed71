"""The body: a distributed tetrahedral mesh, its zones and the map to the input nodes.

Meshes are read on rank 0 with meshio (gmsh 2.2 and 4.x, XDMF, VTK/VTU, Medit and
every tetrahedral format meshio reads), zones are resolved there in the node
numbering of the file, and dolfinx distributes the mesh. Every array a user gets
back (displacements, nodal forces) and every node index a user gives refers to the
order of the file they gave, whatever the partition and dolfinx's reordering.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
from dataclasses import dataclass, field

import numpy as np
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from . import _compat
from ._mpi import on_root
from .checks import body_size
from .zones import ZONE_NAMES, Zone, ZoneError, resolve_zone, triangle_keys

#: Bit of each zone in the facet tag values (a facet may be in several zones).
ZONE_BITS = {"fixed": 1, "loaded": 2, "matching": 4}
#: cell data holding the triangles' integer tags (gmsh's, Medit's references, VTK's and
#: Salome's entity ids, plain names): the first one a file has gives its groups "N"
TAG_ARRAYS = ("gmsh:physical", "medit:ref", "CellEntityIds", "cell_tags", "tags", "ref")
#: a mesh larger than this (m, its bounding box's diagonal) is warned about: no organ is
SIZE_WARNING = 5.0

log = logging.getLogger(__name__)


class MeshError(ValueError):
    """A mesh file or array that cannot be used."""


@dataclass
class Body:
    """A tetrahedral body with its zones, distributed over an MPI communicator.

    Attributes:
        mesh: the dolfinx mesh (reference configuration).
        V: the P1 vector space of displacements (block size 3).
        facet_tags: boundary facets of the zones; the value is a bit mask of
            `ZONE_BITS`, so a facet can be both loaded and matched.
        zones: name -> `Zone` in input numbering (identical on every rank).
        n_input: number of nodes of the input file.
        input_points: (n_input, 3) coordinates of the input nodes (every rank).
        dof_input: input node index of each local block dof (owned, then ghosts).
    """

    mesh: dmesh.Mesh
    V: fem.FunctionSpace
    facet_tags: dmesh.MeshTags
    zones: dict[str, Zone]
    n_input: int
    input_points: np.ndarray
    dof_input: np.ndarray
    #: (c, 4) tetrahedra of the input file, in its node numbering (every rank)
    input_cells: np.ndarray = field(repr=False, default=None)
    _input_dof: np.ndarray = field(repr=False, default=None)
    _global_input: np.ndarray = field(repr=False, default=None)

    def __post_init__(self):
        self._input_dof = np.full(self.n_input, -1, dtype=np.int32)
        self._input_dof[self.dof_input] = np.arange(len(self.dof_input), dtype=np.int32)

    @property
    def comm(self) -> MPI.Comm:
        return self.mesh.comm

    @property
    def n_owned(self) -> int:
        """Number of block dofs (nodes) this rank owns."""
        return self.V.dofmap.index_map.size_local

    def global_input(self) -> np.ndarray:
        """Input node index of every global block dof (identical on all ranks)."""
        if self._global_input is None:
            imap = self.V.dofmap.index_map
            own = np.arange(self.n_owned, dtype=np.int32)
            glob = np.asarray(imap.local_to_global(own), dtype=np.int64)
            parts = self.comm.allgather((glob, self.dof_input[: self.n_owned]))
            self._global_input = np.empty(imap.size_global, dtype=np.int64)
            for g, i in parts:
                self._global_input[g] = i
        return self._global_input

    def ds(self, zone: str) -> ufl.Measure:
        """The surface measure over the facets of a zone."""
        bit = ZONE_BITS[zone]
        ids = tuple(v for v in range(1, 8) if v & bit)
        return ufl.Measure("ds", domain=self.mesh, subdomain_data=self.facet_tags,
                           subdomain_id=ids)

    def local_dofs(self, input_nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local block dofs of input nodes present on this rank.

        Returns:
            (positions, dofs): indices into ``input_nodes`` found on this rank, and
            their local block dofs (owned or ghost).
        """
        d = self._input_dof[np.asarray(input_nodes, dtype=np.int64)]
        pos = np.flatnonzero(d >= 0)
        return pos, d[pos]

    def owned_dofs(self, input_nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Like `local_dofs`, restricted to the dofs this rank owns."""
        pos, d = self.local_dofs(input_nodes)
        keep = d < self.n_owned
        return pos[keep], d[keep]

    def to_input_order(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Gather a nodal field to an (n_input, k) array in input order, on every rank.

        Args:
            values: local block values (n_local_or_owned, k), e.g.
                ``u.x.array.reshape(-1, 3)``.
            fill: value of input nodes that no tetrahedron uses.
        """
        values = np.asarray(values).reshape(len(values), -1)
        im = self.V.dofmap.index_map
        if len(values) not in (im.size_local, im.size_local + im.num_ghosts):
            raise ValueError(f"a nodal field of this body has {im.size_local} owned rows "
                             f"(or {im.size_local + im.num_ghosts} with ghosts) on this rank, "
                             f"got {len(values)}: is it a P1 field of this mesh?")
        own = slice(0, self.n_owned)
        out = np.full((self.n_input, values.shape[1]), fill, dtype=values.dtype)
        return self.gather_rows(out, self.dof_input[own], values[own])

    # The two collectives below make none on one rank: runs on threads (the
    # cross-validation's folds) may then share the communicator, which concurrent
    # collectives may not.
    def sum_over_ranks(self, value: np.ndarray) -> np.ndarray:
        """The sum over the ranks of each rank's ``value``, on every rank."""
        return value if self.comm.size == 1 else self.comm.allreduce(value, op=MPI.SUM)

    def gather_rows(self, out: np.ndarray, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Write each rank's ``values`` into rows ``rows`` of ``out``, on every rank.

        Args:
            out: the array to fill, the same shape on every rank.
            rows: this rank's row indices into ``out``.
            values: this rank's rows, ``out[rows]``'s shape.

        Returns:
            ``out``.
        """
        parts = [(rows, values)] if self.comm.size == 1 else self.comm.allgather((rows, values))
        for idx, val in parts:
            out[idx] = val
        return out

    def from_input_order(self, values: np.ndarray) -> np.ndarray:
        """Local block values (owned and ghost) of an input-ordered nodal field."""
        values = np.asarray(values)
        if values.shape[0] != self.n_input:
            raise ValueError(f"expected {self.n_input} rows (one per input node), "
                             f"got {values.shape[0]}")
        return values[self.dof_input]

    def function(self, values: np.ndarray | None = None, name: str = "u") -> fem.Function:
        """A displacement-space Function, optionally set from an input-ordered field."""
        u = fem.Function(self.V, name=name)
        if values is not None:
            values = np.asarray(values).reshape(self.n_input, 3)
            u.x.array[:] = self.from_input_order(values).ravel()
        return u


def read_mesh_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """Read a tetrahedral mesh with meshio (or, for dolfinx's XDMF of a mesh and its
    meshtags, which meshio does not read, from its grids).

    The triangles' groups: gmsh's physical groups (by name and tag), the integer tags
    of `TAG_ARRAYS` (Medit's references, VTK's entity ids; "N"), other formats' named
    cell sets (Abaqus's element sets), dolfinx's meshtags values ("N").

    Returns:
        points (n, 3), tets (c, 4), surface groups (name -> triangles) and
        physical tag -> name.

    Raises:
        MeshError: when the file is missing, unreadable or has no tetrahedra.
    """
    import meshio

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshError(f"mesh file not found: {path}")
    # .msh is tried as ANSYS first, whose failure meshio prints (a blank line on
    # stdout); when no format fits meshio calls sys.exit: both caught here
    fmt = "gmsh" if path.lower().endswith(".msh") else None
    said = io.StringIO()
    try:
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            m = meshio.read(path, file_format=fmt)
    except (Exception, SystemExit) as e:  # meshio raises many kinds; say which file failed
        why = str(e) if not isinstance(e, SystemExit) else " ".join(said.getvalue().split())
        why = why.removeprefix("Error: ")
        if path.lower().endswith(".xdmf"):  # dolfinx's: a mesh grid and meshtags grids,
            try:  # which meshio does not read
                return _read_xdmf_grids(path)
            except Exception as e2:  # noqa: BLE001 - neither reader: say both
                why = f"{why}; as dolfinx's mesh and meshtags grids: {e2}"
        raise MeshError(f"cannot read mesh {path}: {why or type(e).__name__}") from None
    tets = [c.data for c in m.cells if c.type == "tetra"]
    if not tets:
        kinds = sorted({c.type for c in m.cells})
        raise MeshError(f"{path} has no linear tetrahedra (cell types: {kinds})")
    tets = np.concatenate(tets).astype(np.int64)
    # MSH 2.2 writes an element once per physical group: a volume in two groups gives
    # every tetrahedron twice
    tets = _each_once(tets)
    points = np.asarray(m.points, dtype=np.float64)
    if points.shape[1] == 2:
        raise MeshError(f"{path} is a 2-D mesh; liverreg needs 3-D tetrahedra")
    tag_names = {int(v[0]): k for k, v in m.field_data.items() if len(v) > 1 and int(v[1]) == 2}
    groups: dict[str, list] = {}
    gmsh = "gmsh:physical" in m.cell_data
    # the triangles' integer tags, by the name each format gives them
    name = next((n for n in TAG_ARRAYS if n in m.cell_data), None)
    phys = m.cell_data.get(name) if name else None
    if phys is not None:
        for block, tags in zip(m.cells, phys, strict=True):
            if block.type != "triangle":
                continue
            tags = np.asarray(tags).astype(np.int64).ravel()
            for t in np.unique(tags):
                if t == 0 and not gmsh:  # (Medit's and VTK's "no reference")
                    continue
                name = tag_names.get(int(t), str(int(t)))
                tag_names.setdefault(int(t), name)
                groups.setdefault(name, []).append(block.data[tags == t])
    # MSH 4.1: meshio's "gmsh:physical" keeps one tag per surface, so a surface in two
    # groups (the loaded zone inside the matching one) would be in one only; its cell
    # sets hold every group's cells
    # (other formats' named sets, e.g. Abaqus's element sets, are groups by their names)
    surface_names = {n for t, n in tag_names.items()}
    for name, blocks in (m.cell_sets or {}).items():
        if gmsh and name not in surface_names or name.startswith("gmsh:"):
            continue
        for block, idx in zip(m.cells, blocks, strict=False):
            if block.type == "triangle" and idx is not None and len(idx):
                groups.setdefault(name, []).append(block.data[np.asarray(idx, dtype=np.int64)])
    out = {k: _each_once(np.concatenate(v).astype(np.int64)) for k, v in groups.items()}
    return points, tets, out, tag_names


def _each_once(cells: np.ndarray) -> np.ndarray:
    """The cells (rows of node indices), each once whatever its nodes' order, in the
    order first met."""
    _, first = np.unique(np.sort(cells, axis=1), axis=0, return_index=True)
    return cells if len(first) == len(cells) else cells[np.sort(first)]


def _xdmf_data(item, folder: str) -> np.ndarray:
    """The array of an XDMF DataItem: inline (XML) or a dataset of an HDF5 file."""
    dims = [int(d) for d in item.get("Dimensions", "").split()]
    text = (item.text or "").strip()
    if item.get("Format", "XML").upper() == "HDF":
        import h5py

        file, _, dataset = text.partition(":")
        with h5py.File(os.path.join(folder, file), "r") as f:
            data = np.asarray(f[dataset])
    else:
        data = np.array(text.split(), dtype=float)
    return data.reshape(dims) if dims else data


def _read_xdmf_grids(path: str) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """A mesh written by dolfinx (XDMFFile.write_mesh, then write_meshtags): the
    tetrahedra's grid, and triangle grids whose cell attribute tags them (groups "N",
    node numbers those of the file's geometry)."""
    import xml.etree.ElementTree as ET

    folder = os.path.dirname(os.path.abspath(path))
    points = tets = None
    tagged: dict[str, list] = {}
    for grid in ET.parse(path).getroot().iter("Grid"):
        topo, geo = grid.find("Topology"), grid.find("Geometry")
        if geo is not None and points is None:
            if geo.get("GeometryType", "XYZ").upper() != "XYZ":
                raise MeshError(f"geometry type {geo.get('GeometryType')}, not XYZ")
            points = _xdmf_data(geo.find("DataItem"), folder).reshape(-1, 3)
        if topo is None:
            continue
        kind = topo.get("TopologyType", "").lower()
        cells = _xdmf_data(topo.find("DataItem"), folder).astype(np.int64)
        if kind == "tetrahedron" and tets is None:
            tets = cells.reshape(-1, 4)
        elif kind == "triangle":
            for att in grid.findall("Attribute"):
                if att.get("Center", "Node").lower() != "cell":
                    continue
                values = _xdmf_data(att.find("DataItem"), folder).ravel().astype(np.int64)
                tris = cells.reshape(-1, 3)
                # the first tagged grid's groups are "N" (tag N); another's "NAME:N"
                prefix = "" if not tagged else f"{grid.get('Name', 'grid')}:"
                for t in np.unique(values):
                    tagged.setdefault(f"{prefix}{int(t)}", []).append(tris[values == t])
    if points is None or tets is None:
        raise MeshError("no grid of tetrahedra with a geometry")
    groups = {k: _each_once(np.concatenate(v)) for k, v in tagged.items()}
    return points.astype(np.float64), tets, groups, {int(k): k for k in groups if ":" not in k}


def load_mesh(
    path: str | os.PathLike,
    fixed=None,
    loaded=None,
    matching=None,
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> Body:
    """Read a tetrahedral mesh file and its zones (see `liverreg.zones`).

    Args:
        path: a mesh file in metres (gmsh 2.2/4.x, XDMF, anything meshio reads); for
            a mesh in other units, `read_mesh_file`, scale the points, then
            `create_body`.
        fixed, loaded, matching: each zone as a physical group's name, node
            indices or boundary triangles (k, 3) in the file's node order, a
            ``.npy``/``.txt`` file of them, or a selector (`liverreg.zones.Box`,
            `Ball`, `NormalCone`, joined by ``&``; in metres); None: the group of
            that name, if the mesh has one.
        comm: the MPI communicator the body is distributed over.

    Returns:
        The distributed `Body`, its zones resolved. Collective; rank 0 reads.
    """
    # rank 0 reads, its error raised on every rank; create_body sends the arrays
    read: dict = {}
    on_root(comm, lambda: read.update(data=read_mesh_file(path)))
    points, tets, groups, tag_names = read.get("data", (None,) * 4)
    return create_body(points, tets, fixed=fixed, loaded=loaded, matching=matching,
                       groups=groups, group_tags=tag_names, comm=comm)


def create_body(
    points: np.ndarray,
    tets: np.ndarray,
    fixed=None,
    loaded=None,
    matching=None,
    groups: dict[str, np.ndarray] | None = None,
    group_tags: dict[int, str] | None = None,
    comm: MPI.Comm = MPI.COMM_WORLD,
) -> Body:
    """Build a distributed body from node coordinates and tetrahedra in input numbering.

    Args:
        points: (n, 3) node coordinates (metres); rank 0's are used.
        tets: (c, 4) node indices of the tetrahedra; rank 0's are used.
        fixed, loaded, matching: zone specifications (see `liverreg.zones`), rank
            0's are used; a zone left as None defaults to the physical group of
            that name when the mesh has one, and is otherwise absent. Nodes that
            no tetrahedron uses are dropped from the zones.
        groups: physical surface groups, name -> (k, 3) triangles.
        group_tags: physical tag -> group name.

    Raises:
        MeshError: on malformed arrays. ZoneError: on bad zones.
    """
    # rank 0 checks the input and resolves the zones (reading zone files there
    # only); every rank then gets the same arrays, or the same error
    points, tets, zones = on_root(comm, _prepare, points, tets, {
        "fixed": fixed, "loaded": loaded, "matching": matching}, groups, group_tags)
    n_input = len(points)

    msh = _compat.create_mesh(comm, tets if comm.rank == 0 else np.empty((0, 4), np.int64),
                              points if comm.rank == 0 else np.empty((0, 3)))
    tdim = msh.topology.dim
    local_cells = msh.topology.index_map(tdim).size_local
    if comm.allreduce(local_cells, op=MPI.MIN) == 0:
        raise MeshError(f"{len(tets)} tetrahedra on {comm.size} ranks: the partition left a "
                        "rank without any; run this mesh on fewer ranks")
    V = _compat.vector_space(msh)

    # input index of every local geometry node, and of every local block dof
    node_input = np.asarray(msh.geometry.input_global_indices, dtype=np.int64)
    geo = _compat.geometry_dofmap(msh)
    dofs = _compat.dofmap_list(V)
    nloc = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
    dof_input = np.full(nloc, -1, dtype=np.int64)
    dof_input[dofs.ravel()] = node_input[geo.ravel()]

    # tag local boundary facets by the zones whose triangles they are
    msh.topology.create_connectivity(tdim - 1, tdim)
    facets = dmesh.exterior_facet_indices(msh.topology)
    fnodes = node_input[_compat.entities_to_geometry(msh, tdim - 1, facets)]
    keys = triangle_keys(fnodes, n_input)
    values = np.zeros(len(facets), dtype=np.int32)
    for name, z in zones.items():
        values[np.isin(keys, triangle_keys(z.triangles, n_input))] |= ZONE_BITS[name]
    keep = values > 0
    order = np.argsort(facets[keep])
    tags = dmesh.meshtags(msh, tdim - 1, facets[keep][order].astype(np.int32), values[keep][order])
    return Body(mesh=msh, V=V, facet_tags=tags, zones=zones, n_input=n_input,
                input_points=points, dof_input=dof_input, input_cells=tets)


def _prepare(points, tets, specs, groups, group_tags):
    """Check the input arrays and resolve the zones (rank 0)."""
    groups = dict(groups or {})
    group_tags = dict(group_tags or {})
    points = np.array(points, dtype=np.float64)  # a copy: the caller's may change later
    tets = np.asarray(tets)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise MeshError(f"points must be a finite (n, 3) array, got shape {points.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
        raise MeshError(f"tetrahedra must be a non-empty (c, 4) array, got shape {tets.shape}")
    if tets.min() < 0 or tets.max() >= len(points):
        raise MeshError(f"tetrahedra refer to nodes outside [0, {len(points)})")
    tets = tets.astype(np.int64)
    _check_cells(points, tets)
    used = np.zeros(len(points), dtype=bool)
    used[tets] = True
    zones: dict[str, Zone] = {}
    for name in ZONE_NAMES:
        spec = specs[name]
        if spec is None and name in groups:
            spec = name
        if spec is not None:
            z = resolve_zone(name, spec, points, tets, groups, group_tags)
            nodes = z.nodes[used[z.nodes]]
            if nodes.size == 0:
                raise ZoneError(f"{name} zone: none of its nodes belongs to a tetrahedron")
            zones[name] = Zone(nodes=nodes, triangles=z.triangles)
    if "fixed" in zones:
        clamped = points[zones["fixed"].nodes]
        # fewer than 3 non-collinear clamped nodes leave a rotation free: a singular
        # stiffness, which a factorisation may still "solve" into 1e11 m
        if len(clamped) < 3 or np.linalg.matrix_rank(
                clamped[1:] - clamped[0], tol=1e-9 * max(np.ptp(points), 1e-300)) < 2:
            raise ZoneError(f"fixed zone: {len(clamped)} clamped node(s) on a line do not "
                            "hold the body (a rotation stays free); clamp a surface")
    size = body_size(points[used])
    if size > SIZE_WARNING:
        log.warning("the mesh is %.3g m across: no organ is; lengths in millimetres read "
                    "as metres? (scale the points by 1e-3; --mesh-units mm on the command "
                    "line)", size)
    return points, tets, zones


def _check_cells(points: np.ndarray, tets: np.ndarray) -> None:
    """Refuse degenerate, inconsistently oriented or disconnected tetrahedra."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    signed = _signed_volumes(points, tets)
    vol = np.abs(signed)
    flat = vol <= 1e-14 * vol.max()
    if np.any(flat):
        raise MeshError(f"{np.count_nonzero(flat)} of {len(tets)} tetrahedra have zero volume")
    # a mesh generator orients every cell alike; cells of the other orientation are
    # inverted (a folded mesh, or cells with two nodes swapped)
    negative = np.count_nonzero(signed < 0)
    minority = min(negative, len(tets) - negative)
    if minority:
        raise MeshError(f"{minority} of {len(tets)} tetrahedra are inverted (their orientation "
                        "is opposite to the others'): the mesh is folded or its cells' node "
                        "order is broken; re-mesh or reorient them")
    # pieces: tetrahedra joined through shared nodes
    n = len(points)
    rows = np.repeat(tets[:, 0], 3)
    cols = tets[:, 1:].ravel()
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    pieces, sizes = np.unique(label[tets[:, 0]], return_counts=True)
    if len(pieces) > 1:
        # cells that share no node though they touch: coincident copies of nodes (an
        # exporter writing each cell's own corners), not a mesh of several bodies
        used = points[np.unique(tets)]
        distinct = len(np.unique(used, axis=0))
        if distinct < len(used):
            raise MeshError(f"the mesh has {len(pieces)} disconnected pieces, and "
                            f"{len(used) - distinct} of its {len(used)} nodes are coincident "
                            "copies of others: its cells do not share their corners; merge "
                            "the coincident nodes (gmsh's Coherence Mesh, ParaView's Clean "
                            "to Grid)")
        raise MeshError(f"the mesh has {len(pieces)} disconnected pieces (of "
                        f"{', '.join(map(str, sorted(sizes, reverse=True)[:5]))} tetrahedra): "
                        "keep one body per mesh")


def _signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = points[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]),
                     p[:, 3] - p[:, 0]) / 6.0


__all__ = ["Body", "MeshError", "ZoneError", "create_body", "load_mesh", "read_mesh_file"]
