"""Mesh loading in every format, zones in every form, and the input node order."""

from __future__ import annotations

import meshio
import numpy as np
import pytest
from mpi4py import MPI
from scenes import BOX, make_body

import liverreg as lr
from liverreg.zones import boundary_triangles

serial = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="writes files from one rank")
#: the library's warnings are rank 0's (liverreg._RankZero): what other ranks log is none
OTHER_RANK = MPI.COMM_WORLD.rank > 0


def _shuffled_copy(path, tmp_path, fmt, ext):
    """The same mesh with its nodes in a random order, written in another format."""
    m = meshio.read(path)
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(m.points))  # new node i is old node perm[i]
    inv = np.argsort(perm)
    cells = [meshio.CellBlock(c.type, inv[c.data]) for c in m.cells]
    out = meshio.Mesh(m.points[perm], cells, cell_data=m.cell_data, field_data=m.field_data)
    dest = tmp_path / f"shuffled.{ext}"
    meshio.write(dest, out, file_format=fmt)
    return dest, perm


def _identity_field_roundtrip(body):
    """The input node of every dof sits where dolfinx puts that dof; u = X round-trips."""
    xdof = body.V.tabulate_dof_coordinates()[:, :3]
    assert np.allclose(xdof, body.input_points[body.dof_input])
    u = body.function(body.input_points)
    assert np.allclose(u.x.array.reshape(-1, 3), xdof)
    return body.to_input_order(u.x.array.reshape(-1, 3))


@serial
@pytest.mark.parametrize("fmt,ext", [("gmsh22", "msh"), ("xdmf", "xdmf"), ("vtu", "vtu")])
def test_formats_keep_input_order(box_mesh, tmp_path, fmt, ext):
    src = box_mesh(1.0, 0.5, 0.5, 0.25)
    dest, perm = _shuffled_copy(src, tmp_path, fmt, ext)
    points = meshio.read(dest).points
    fixed = np.flatnonzero(points[:, 0] < 1e-9)
    body = lr.load_mesh(dest, fixed=fixed)
    assert np.array_equal(body.input_points, points)
    assert np.allclose(_identity_field_roundtrip(body), points)
    assert np.array_equal(body.zones["fixed"].nodes, fixed)


@serial
@pytest.mark.parametrize("kind", ["medit", "abaqus", "dolfinx-xdmf"])
def test_other_formats_zones(box_mesh, tmp_path, kind):
    # the surface groups other writers keep: Medit's references, Abaqus's element
    # sets, dolfinx's meshtags grid (an XDMF of two grids, which meshio cannot read)
    src = box_mesh(1.0, 0.5, 0.5, 0.25)
    points, tets, groups, _ = lr.read_mesh_file(src)
    names = ("left", "top", "right")
    tris = np.concatenate([groups[k] for k in names])
    ref = np.concatenate([np.full(len(groups[k]), i + 2) for i, k in enumerate(names)])
    if kind == "medit":
        path = tmp_path / "box.mesh"
        meshio.write(path, meshio.Mesh(points, [("tetra", tets), ("triangle", tris)],
                                       cell_data={"medit:ref": [np.ones(len(tets), int), ref]}))
        specs = {"fixed": 2, "loaded": 3, "matching": 4}
    elif kind == "abaqus":
        path = tmp_path / "box.inp"
        sets = {k: [np.array([], int), np.flatnonzero(ref == i + 2)] for i, k in enumerate(names)}
        meshio.write(path, meshio.Mesh(points, [("tetra", tets), ("triangle", tris)],
                                       cell_sets=sets))
        specs = {"fixed": "left", "loaded": "top", "matching": "right"}
    else:
        from dolfinx.io import XDMFFile

        from liverreg import _compat

        path = tmp_path / "box.xdmf"
        body = lr.load_mesh(src, fixed="left", loaded="top", matching="right")
        from dolfinx import mesh as dmesh

        ft = body.facet_tags
        other = dmesh.meshtags(body.mesh, 2, ft.indices, np.ones(len(ft.indices), np.int32))
        other.name = "other"
        with XDMFFile(MPI.COMM_SELF, str(path), "w") as f:
            f.write_mesh(body.mesh)
            ft.name = "facet_tags"
            _compat.write_meshtags(f, ft, body.mesh)
            _compat.write_meshtags(f, other, body.mesh)  # a second grid: "other:1"
        specs = {"fixed": 1, "loaded": 2, "matching": 4}  # (liverreg's zone bits)
        points, _, read, _ = lr.read_mesh_file(path)  # dolfinx's node order
        assert len(read["other:1"]) == len(ft.indices) and len(read["1"]) == len(groups["left"])
    body = lr.load_mesh(path, **specs)
    assert np.array_equal(body.input_points, points)
    x = body.input_points
    assert np.allclose(x[body.zones["fixed"].nodes, 0], 0.0)
    assert np.allclose(x[body.zones["loaded"].nodes, 2], 0.5)
    assert np.allclose(x[body.zones["matching"].nodes, 0], 1.0)
    for z, k in zip(("fixed", "loaded", "matching"), names, strict=True):
        assert len(body.zones[z].triangles) == len(groups[k]), z


def test_physical_groups_and_identity_roundtrip(box_mesh):
    # the box is gmsh's own MSH 4.1 output
    body = lr.load_mesh(box_mesh(1.0, 0.5, 0.5, 0.25), fixed="left", loaded="top",
                        matching="right")
    x = body.input_points
    assert np.allclose(x[body.zones["fixed"].nodes, 0], 0.0)
    assert np.allclose(x[body.zones["loaded"].nodes, 2], 0.5)
    assert np.allclose(_identity_field_roundtrip(body), x)
    # the tagged facets integrate to the face areas
    from dolfinx import fem

    from liverreg import _compat
    one = fem.Constant(body.mesh, _compat.scalar_type(1.0))
    for zone, area in [("fixed", 0.25), ("loaded", 0.5), ("matching", 0.25)]:
        a = body.comm.allreduce(fem.assemble_scalar(_compat.form(one * body.ds(zone))), MPI.SUM)
        assert np.isclose(a, area), (zone, a)


@pytest.mark.parametrize("version", [2.2, 4.1])
def test_overlapping_physical_groups_are_read_whole(tmp_path, version):
    """A surface in two physical groups (the loaded face also seen) is in both, in either
    gmsh format, and a volume in two physical groups gives each tetrahedron once (MSH
    2.2 writes it once per group; meshio's 4.1 reader keeps one group per surface)."""
    if MPI.COMM_WORLD.rank != 0:
        pytest.skip("gmsh writes on one rank")
    import gmsh

    path = tmp_path / f"overlap{version}.msh"
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        v = gmsh.model.occ.addBox(0, 0, 0, 0.1, 0.05, 0.05)
        gmsh.model.occ.synchronize()
        faces = {}
        for dim, tag in gmsh.model.getBoundary([(3, v)], oriented=False):
            faces[tag] = np.array(gmsh.model.occ.getCenterOfMass(dim, tag))
        top = next(t for t, c in faces.items() if abs(c[2] - 0.05) < 1e-9)
        front = next(t for t, c in faces.items() if abs(c[1]) < 1e-9)
        left = next(t for t, c in faces.items() if abs(c[0]) < 1e-9)
        for name, tags in (("fixed", [left]), ("loaded", [top]), ("matching", [top, front])):
            gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, tags), name)
        for name in ("organ", "liver"):
            gmsh.model.setPhysicalName(3, gmsh.model.addPhysicalGroup(3, [v]), name)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.0125)
        gmsh.model.mesh.generate(3)
        gmsh.option.setNumber("Mesh.MshFileVersion", version)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    points, tets, groups, _ = lr.read_mesh_file(path)
    assert len(np.unique(np.sort(tets, axis=1), axis=0)) == len(tets)
    z = points[groups["matching"]].mean(axis=1)
    on_top = np.abs(z[:, 2] - 0.05) < 1e-9
    on_front = np.abs(z[:, 1]) < 1e-9
    assert on_top.any() and on_front.any() and np.all(on_top | on_front)
    assert len(groups["matching"]) == len(groups["loaded"]) + on_front.sum()
    body = lr.create_body(points, tets, groups=groups, fixed="fixed", loaded="loaded",
                          matching="matching", comm=MPI.COMM_SELF)
    assert len(body.zones["matching"].triangles) == len(groups["matching"])


def test_a_field_of_another_size_is_refused(box_mesh):
    """Input order is for the body's P1 fields: a cell-wise one is an error, not rows of
    meaningless values."""
    body = make_body(box_mesh(*BOX, 0.0125))
    n = body.V.dofmap.index_map.size_local
    assert body.to_input_order(np.zeros((n, 3))).shape == (body.n_input, 3)
    with pytest.raises(ValueError, match="P1 field of this mesh"):
        body.to_input_order(np.zeros((n + 7, 3)))


def test_zone_specifications_agree(box_mesh, tmp_path):
    path = box_mesh(1.0, 0.5, 0.5, 0.25)
    ref = lr.load_mesh(path, loaded="top").zones["loaded"]
    d = tmp_path / f"r{MPI.COMM_WORLD.rank}"
    d.mkdir()
    np.save(d / "nodes.npy", ref.nodes)
    np.savetxt(d / "nodes.txt", ref.nodes, fmt="%d")
    np.save(d / "tris.npy", ref.triangles[:, ::-1])  # orientation does not matter
    # triangles as a spreadsheet writes them: a header, commas
    np.savetxt(d / "tris.csv", ref.triangles, fmt="%d", delimiter=",", header="a,b,c",
               comments="")
    (d / "bad.csv").write_text("a,b,c\n1,2,3\n4,5\n")
    with pytest.raises(lr.ZoneError, match="loaded zone: cannot read .*bad.csv"):
        lr.load_mesh(path, loaded=str(d / "bad.csv"))
    specs = [d / "nodes.npy", str(d / "nodes.txt"), str(d / "tris.npy"), str(d / "tris.csv"),
             ref.nodes,
             lr.Box((-1, -1, 0.5 - 1e-9), (2, 2, 1)), lr.NormalCone((0, 0, 1), 10.0),
             lr.Box((-1, -1, 0.4), (2, 2, 1)) & lr.NormalCone((0, 0, 1), 45.0)]
    for spec in specs:
        z = lr.load_mesh(path, loaded=spec).zones["loaded"]
        assert np.array_equal(z.nodes, ref.nodes), spec
        assert np.array_equal(np.sort(np.sort(z.triangles, 1), 0),
                              np.sort(np.sort(ref.triangles, 1), 0))


def test_zone_files_as_masks_or_one_based(box_mesh, tmp_path):
    """A 0/1 column per node is a mask; triangles or indices that fit only 1-based (gmsh's
    node numbers) are refused, saying so, not read as other nodes."""
    path = box_mesh(1.0, 0.5, 0.5, 0.25)
    ref = lr.load_mesh(path, loaded="top").zones["loaded"]
    n = len(meshio.read(path).points)
    d = tmp_path / f"o{MPI.COMM_WORLD.rank}"
    d.mkdir()
    mask = np.zeros(n, int)
    mask[ref.nodes] = 1
    np.savetxt(d / "mask.txt", mask, fmt="%d")
    z = lr.load_mesh(path, loaded=str(d / "mask.txt")).zones["loaded"]
    assert np.array_equal(z.nodes, ref.nodes)
    np.savetxt(d / "mask+1.txt", np.append(mask, 0), fmt="%d")  # another mesh's mask
    with pytest.raises(lr.ZoneError, match=f"make a mask of another mesh: this one has {n}"):
        lr.load_mesh(path, loaded=str(d / "mask+1.txt"))
    np.savetxt(d / "tris1.txt", ref.triangles + 1, fmt="%d")
    with pytest.raises(lr.ZoneError, match="faces of the mesh only when read as 1-based"):
        lr.load_mesh(path, loaded=str(d / "tris1.txt"))
    last = np.array([n - 3, n - 2, n - 1]) + 1  # the last node, 1-based: one past the end
    with pytest.raises(lr.ZoneError, match=r"got \[\d+, \d+\] \(1-based"):
        lr.load_mesh(path, loaded=last)


def test_ball_and_integer_tag(box_mesh):
    path = box_mesh(1.0, 0.5, 0.5, 0.25)
    m = meshio.read(path)
    tag = int(m.field_data["top"][0])
    z = lr.load_mesh(path, loaded=tag).zones["loaded"]
    assert np.allclose(m.points[z.nodes, 2], 0.5)
    b = lr.load_mesh(path, loaded=lr.Ball((1.0, 0.25, 0.25), 0.3)).zones["loaded"]
    assert np.all(np.linalg.norm(m.points[b.nodes] - [1.0, 0.25, 0.25], axis=1) <= 0.3)


@pytest.mark.parametrize("spec,message", [
    ("nowhere", "neither a physical group"),
    (99, "no physical group with tag"),
    (np.array([0, 10**7]), "must be in"),
    (np.array([[0, 1, 2, 3]]), "expected node indices"),
    (np.array([0.5]), "integers"),
    (lr.Box((5, 5, 5), (6, 6, 6)), "is empty"),
    (lr.Ball((0, 0, 0), -1.0), "radius"),
    (lr.NormalCone((0, 0, 0), 10), "non-zero"),
])
def test_bad_zones_raise_clear_errors(box_mesh, spec, message):
    with pytest.raises(lr.ZoneError, match=message):
        lr.load_mesh(box_mesh(1.0, 0.5, 0.5, 0.25), loaded=spec)


def test_interior_triangle_is_rejected(box_mesh):
    m = meshio.read(box_mesh(1.0, 0.5, 0.5, 0.25))
    tets = m.cells_dict["tetra"]
    bnd = {tuple(sorted(t)) for t in boundary_triangles(tets)[0]}
    inner = next(t for t in (tets[:, [0, 1, 2]]) if tuple(sorted(t)) not in bnd)
    with pytest.raises(lr.ZoneError, match="not boundary faces"):
        lr.load_mesh(box_mesh(1.0, 0.5, 0.5, 0.25), matching=np.array([inner]))


def test_bad_files_and_arrays(tmp_path, box_mesh):
    with pytest.raises(lr.MeshError, match="not found"):
        lr.load_mesh(tmp_path / "missing.msh")
    with pytest.raises(lr.MeshError, match="points must be"):
        lr.create_body(np.zeros((4, 2)), np.array([[0, 1, 2, 3]]))
    with pytest.raises(lr.MeshError, match="outside"):
        lr.create_body(np.eye(3, 3).tolist() + [[0, 0, 0]], np.array([[0, 1, 2, 7]]))
    with pytest.raises(lr.MeshError, match="zero volume"):
        lr.create_body(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.]]),
                       np.array([[0, 1, 2, 3]]))
    if MPI.COMM_WORLD.rank == 0:
        bad = tmp_path / "tri.vtu"
        meshio.write(bad, meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]))
    MPI.COMM_WORLD.barrier()
    bad = MPI.COMM_WORLD.bcast(str(tmp_path / "tri.vtu"), root=0)
    with pytest.raises(lr.MeshError, match="no linear tetrahedra"):
        lr.load_mesh(bad)


def test_forward_model_needs_fixed_zone(box_mesh):
    body = lr.load_mesh(box_mesh(1.0, 0.5, 0.5, 0.25), fixed=None, loaded="top")
    with pytest.raises(ValueError, match="no fixed zone"):
        lr.ForwardModel(body, lr.LinearElastic(1.0, 0.3))


def test_a_fixed_zone_that_cannot_hold_the_body_is_refused(box_mesh):
    # one node, or nodes on a line, leave a rotation free: the factorisation of the
    # singular stiffness "solved" that into 1e11 m
    path = box_mesh(1.0, 0.5, 0.5, 0.25)
    points = lr.read_mesh_file(path)[0]
    edge = np.flatnonzero((np.abs(points[:, 0]) < 1e-9) & (np.abs(points[:, 1]) < 1e-9))
    assert len(edge) >= 3  # the edge x = y = 0: collinear
    for nodes in (edge[:1], edge):
        with pytest.raises(lr.ZoneError, match="fixed zone: .* do not hold the body"):
            lr.load_mesh(path, fixed=nodes, loaded="top", matching="top")


def test_the_callers_arrays_are_copied_and_a_huge_mesh_is_warned_about(box_mesh, caplog):
    points, tets, groups, tags = lr.read_mesh_file(box_mesh(1.0, 0.5, 0.5, 0.25))
    body = lr.create_body(points, tets, fixed="left", groups=groups, group_tags=tags)
    kept = body.input_points.copy()
    points += 0.002  # the caller's array, changed afterwards, is not the body's
    assert np.array_equal(body.input_points, kept)
    assert "across" not in caplog.text
    lr.create_body(points * 1e3, tets, fixed="left", groups=groups, group_tags=tags)
    if MPI.COMM_WORLD.rank == 0:
        assert "1.22e+03 m across" in caplog.text and "millimetres" in caplog.text


def test_boolean_mask_and_orphan_nodes(box_mesh):
    points, tets, groups, tags = lr.read_mesh_file(box_mesh(1.0, 0.5, 0.5, 0.25))
    # an extra node that no tetrahedron uses, as gmsh files often have
    points = np.vstack([points, [[5.0, 5.0, 5.0]]])
    orphan = len(points) - 1
    top = np.append(np.unique(groups["top"]), orphan)
    mask = np.zeros(len(points), bool)
    mask[np.unique(groups["left"])] = True
    body = lr.create_body(points, tets, fixed=mask, matching=top, groups=groups,
                          group_tags=tags)
    assert np.array_equal(body.zones["fixed"].nodes, np.unique(groups["left"]))
    assert orphan not in body.zones["matching"].nodes
    mf = lr.Misfit(body, points[np.unique(groups["top"])] + [0, 0, 0.01])
    value, _ = mf.value_and_gradient(np.zeros((len(body.dof_input), 3)))
    assert np.isclose(value, 0.01**2 / 2)
    out = body.to_input_order(np.ones((len(body.dof_input), 3)))
    assert np.all(np.isnan(out[orphan])) and not np.isnan(out[:orphan]).any()
    with pytest.raises(lr.ZoneError, match="boolean mask"):
        lr.create_body(points, tets, fixed=mask[:-1])
    with pytest.raises(lr.ZoneError, match="none of its nodes"):
        lr.create_body(points, tets, fixed=[orphan])


def test_inverted_and_disconnected_meshes_are_refused(box_mesh):
    points, tets, groups, tags = lr.read_mesh_file(box_mesh(*BOX, 0.025))
    bad = tets.copy()
    bad[[3, 7]] = bad[[3, 7]][:, [1, 0, 2, 3]]  # two cells with two nodes swapped
    with pytest.raises(lr.MeshError, match="2 of .* inverted"):
        lr.create_body(points, bad)
    twice = np.vstack([points, points + [1.0, 0, 0]])
    with pytest.raises(lr.MeshError, match="2 disconnected pieces"):
        lr.create_body(twice, np.vstack([tets, tets + len(points)]))
    # each cell with its own copies of its corners (as some exporters write): said so
    with pytest.raises(lr.MeshError, match="coincident copies of others: its cells do not "
                                           "share their corners; merge"):
        lr.create_body(points[tets.ravel()], np.arange(tets.size).reshape(-1, 4))
    lr.create_body(points, tets)  # the mesh itself is fine


def test_material_edge_cases(box_mesh, caplog):
    body = make_body(box_mesh(*BOX, 0.0125))
    model = lr.ForwardModel(body, lr.LinearElastic(5000.0, 0.0))  # nu = 0 is valid
    control = lr.Control(body, "l2")
    u = model.solve(control.load(control.uniform((0, 0, 100.0))))
    assert np.abs(u.x.array).max() > 0
    with caplog.at_level("WARNING", logger="liverreg"):
        lr.LinearElastic(5000.0, 0.4999)
    assert "locking" in caplog.text or OTHER_RANK
    caplog.clear()
    with caplog.at_level("WARNING", logger="liverreg"):
        lr.LinearElastic(5000.0, 0.49)
    assert "locking" not in caplog.text


def test_loaded_zone_partly_fixed_is_said(box_mesh, caplog):
    # the patch reaches into the clamped face x = 0
    body = lr.load_mesh(box_mesh(*BOX, 0.025), fixed="left",
                        loaded=lr.Box((-1, -1, BOX[2] - 1e-9), (0.06, 1, BOX[2] + 1e-9)))
    with caplog.at_level("WARNING", logger="liverreg"):
        control = lr.Control(body, "nodal")
    assert len(control.clamped) > 0
    assert "nodes of the loaded zone are in the fixed" in caplog.text or OTHER_RANK
    assert set(control.clamped) <= set(body.zones["fixed"].nodes)
    # a traction zone that only borders the support is as it should be
    caplog.clear()
    with caplog.at_level("WARNING", logger="liverreg"):
        lr.Control(body, "l2")
    assert "fixed zone" not in caplog.text
    over = lr.load_mesh(box_mesh(*BOX, 0.025), fixed="left",
                        loaded=lr.Box((-1, -1, -1), (0.06, 1, 1)))  # the left face too
    with caplog.at_level("WARNING", logger="liverreg"):
        lr.Control(over, "l2")
    assert "triangles of the loaded zone lie in the fixed zone" in caplog.text or OTHER_RANK
    both = lr.load_mesh(box_mesh(*BOX, 0.025), fixed="left", loaded="left")
    with caplog.at_level("WARNING", logger="liverreg"), pytest.raises(ValueError, match="every"):
        lr.Control(both, "l2")
