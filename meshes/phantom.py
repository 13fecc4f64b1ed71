"""Liver-like phantom: a smooth two-lobed tetrahedral organ mesh built with gmsh.

The organ is the union of two ellipsoids (OpenCASCADE kernel), a big, thick
right lobe and a smaller, flatter left lobe, whose junction is rounded by a
fillet so that the whole surface is smooth. It spans about
0.204 x 0.148 x 0.098 m, its bounding box centred at (0, -0.01, 0). Units
are metres.

Axes (right-handed, RAS-like, as seen by a camera looking at the patient's front):

* x: left-right; +x towards the patient's right, where the big right lobe is.
* y: antero-posterior; +y anterior, the side that faces the camera.
* z: cranio-caudal; +z cranial (superior).

Physical groups (names are the contract; the integer tags are in ``GROUPS``):

* volume ``organ``: every tetrahedron.
* surface ``fixed``: a round patch (about 6 % of the surface) on the
  posterior-superior face, near the lobe junction, where the hepatic veins
  and the ligaments hold a real liver.
* surface ``matching``: the anterior (y > 0) surface, outside ``fixed``; the
  one a camera sees and a point cloud is matched to.
* surface ``loaded``: the posterior (y < 0) surface, outside ``fixed``; where
  a tool may push or pull.

Every boundary triangle belongs to exactly one of the three surface groups:
the surface is split with OCC ``fragment`` (by the plane y = 0 and by a ball
around the fixed patch) before meshing, so the group borders are model curves
and the surface mesh follows them exactly. The volume is then meshed as one
region with no inner faces.

Run ``/usr/bin/python3 meshes/phantom.py [--size H] [--output PATH]``; by default
it writes ``phantom.msh`` next to this file (MSH 4.1 ASCII, only the elements of
physical groups). Works with gmsh 4.8 (Debian 12) and 4.13 (Debian 13).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile

import gmsh

# The shared helpers live next to this file; make them importable however
# this file is loaded (as a script, a module of the folder, or by path).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gmshtools import BASE_OPTIONS, GmshSession, mesh_and_write  # noqa: E402

#: Default target edge length (m): about 3 200 nodes, a few seconds to solve.
DEFAULT_SIZE = 0.0075

#: Physical group name -> (dimension, tag). Tags are distinct across
#: dimensions so that readers that flatten tags (meshio, dolfinx) never mix them.
GROUPS: dict[str, tuple[int, int]] = {
    "organ": (3, 1),
    "fixed": (2, 2),
    "matching": (2, 3),
    "loaded": (2, 4),
}

# Lobes: centre (m), semi-axes along x, y, z (m), tilt about the y axis
# (degrees), then where the sphere's seam and poles go (see _ellipsoid). The
# right lobe is big and droops laterally (+x end lower); the left lobe is
# thin and sits higher and more anterior, as in a real liver. Poles are on
# the lobes' flat tops and bottoms, seams on the sides facing the other lobe.
# These values were chosen by trying many placements with gmsh 4.8 and 4.13:
# most others make OCC lose part of the solid when splitting it (caught by
# the volume check in _build_geometry) or give worse tetrahedra.
RIGHT_LOBE = ((0.035, -0.010, 0.0), (0.068, 0.074, 0.048), 12.0, 180.0, 0.0)
LEFT_LOBE = ((-0.045, 0.012, 0.014), (0.058, 0.05, 0.022), -8.0, 0.0, 0.0)
#: Radius of the fillet that rounds the crease between the lobes (m).
FILLET_RADIUS = 0.015
#: The fixed patch is the part of the surface inside a ball of this radius
#: (m), centred on the surface point closest to FIXED_TARGET: posterior and
#: superior, just right of the lobe junction.
FIXED_TARGET = (0.02, -0.07, 0.04)
FIXED_RADIUS = 0.035
#: Plane separating the anterior ("matching") from the posterior ("loaded") side.
SPLIT_Y = 0.0

_OPTIONS = dict(BASE_OPTIONS, **{
    "Mesh.Algorithm": 6,  # Frontal-Delaunay surfaces
    "Mesh.Algorithm3D": 1,  # Delaunay volume
    "Mesh.Optimize": 1,  # remove slivers
    "Mesh.MeshSizeFromCurvature": 0,
    "Mesh.MeshSizeMin": 0,
})


def _ellipsoid(centre: tuple[float, float, float], semi_axes: tuple[float, float, float],
               tilt_deg: float, seam_side_deg: float, pole_deg: float) -> int:
    """Add an ellipsoid to the OCC model and return its volume tag.

    The ellipsoid is a scaled sphere: one periodic face with two poles and a
    seam (a meridian). Where they fall does not change the shape but matters
    a lot to OCC and gmsh 4.8: they fail to split or mesh the face when the
    cutting plane y = SPLIT_Y crosses the seam or passes near a pole, and a
    pole on a sharp or creased spot gives slivers. So, before scaling, the
    sphere is turned about z by ``seam_side_deg`` (seam on the +x side for 0,
    -x for 180) and then about y by ``pole_deg`` (poles leave the z axis in
    the xz plane). The seam thus always lies in the plane y = centre[1],
    parallel to the cut and at least a centimetre from it.
    """
    occ = gmsh.model.occ
    tag = occ.addSphere(0, 0, 0, 1.0)  # poles on z, seam in the half-plane y = 0, x > 0
    occ.rotate([(3, tag)], 0, 0, 0, 0, 0, 1, math.radians(seam_side_deg))
    occ.rotate([(3, tag)], 0, 0, 0, 0, 1, 0, math.radians(pole_deg))
    occ.dilate([(3, tag)], 0, 0, 0, *semi_axes)
    occ.rotate([(3, tag)], 0, 0, 0, 0, 1, 0, math.radians(tilt_deg))
    occ.translate([(3, tag)], *centre)
    return tag


def _closest_surface_point(target: tuple[float, float, float]) -> list[float]:
    """Return the point of the model's surfaces nearest to ``target``."""
    best: tuple[float, list[float]] | None = None
    for _, surf in gmsh.model.getEntities(2):
        point = [float(c) for c in gmsh.model.getClosestPoint(2, surf, list(target))[0]]
        dist = math.dist(point, target)
        if best is None or dist < best[0]:
            best = (dist, point)
    assert best is not None
    return best[1]


def _build_geometry() -> dict[str, list[int]]:
    """Build the split organ solid; return the entity tags of each physical group.

    Raises:
        RuntimeError: If OpenCASCADE mangles the solid (it happens with some
            lobe placements; see ``_ellipsoid``).
    """
    occ = gmsh.model.occ
    right = _ellipsoid(*RIGHT_LOBE)
    left = _ellipsoid(*LEFT_LOBE)
    fused, _ = occ.fuse([(3, right)], [(3, left)])
    occ.synchronize()
    organ = fused[0][1]
    # The crease between the lobes: the curves between the two lobes' faces
    # (a seam or a pole touches a single face).
    crease = [c for _, c in gmsh.model.getEntities(1)
              if len(set(gmsh.model.getAdjacencies(1, c)[0])) == 2]
    organ = occ.fillet([organ], crease, [FILLET_RADIUS])[0][1]
    occ.synchronize()
    volume = occ.getMass(3, organ)  # to check the split below

    # Split the solid so that group borders become model curves, which the
    # surface mesh then follows exactly: a ball around the fixed patch and
    # the half-space y > SPLIT_Y.
    ball = occ.addSphere(*_closest_surface_point(FIXED_TARGET), FIXED_RADIUS)
    big = 1.0  # much larger than the organ
    anterior = occ.addBox(-big, SPLIT_Y, -big, 2 * big, big, 2 * big)
    pieces, children = occ.fragment([(3, organ)], [(3, ball), (3, anterior)])
    inside = set(children[0])  # the pieces of the organ
    occ.remove([p for p in pieces if p not in inside], recursive=True)
    occ.synchronize()
    split_volume = sum(occ.getMass(*p) for p in inside)
    if len(inside) < 3 or abs(split_volume - volume) > 1e-4 * volume:
        raise RuntimeError(f"OCC split the organ into {len(inside)} pieces of total volume "
                           f"{split_volume:.6g} m^3 instead of {volume:.6g} m^3")

    outer = {t for _, t in gmsh.model.getBoundary(sorted(inside), combined=True,
                                                  oriented=False)}

    def outer_faces_in(tool_children: list[tuple[int, int]]) -> set[int]:
        # Faces of the organ's surface that bound a piece lying in the tool.
        vols = [p for p in tool_children if p in inside]
        faces = gmsh.model.getBoundary(vols, combined=False, oriented=False) if vols else []
        return {t for _, t in faces} & outer

    fixed = outer_faces_in(children[1])
    matching = outer_faces_in(children[2]) - fixed
    loaded = outer - fixed - matching

    # The pieces were only needed to split the surface. One volume bounded by
    # the split surface meshes better: the ball and the plane left inside
    # would make thin wedges (and slivers) where they meet the surface. So
    # drop the pieces and the inner faces from the model (not from OCC, which
    # would renumber faces) and mesh a discrete volume bounded by the surface.
    gmsh.model.removeEntities(sorted(inside))
    gmsh.model.removeEntities([(2, t) for _, t in gmsh.model.getEntities(2) if t not in outer])
    organ = gmsh.model.addDiscreteEntity(3, -1, sorted(outer))
    return {"organ": [organ], "fixed": sorted(fixed), "matching": sorted(matching),
            "loaded": sorted(loaded)}


def build_phantom(size: float = DEFAULT_SIZE, output: str | None = None, *,
                  verbose: bool = False) -> str:
    """Mesh the liver phantom and write it as MSH 4.1 ASCII.

    Args:
        size: Target tetrahedron edge length in metres (the maximum mesh
            size). The default gives about 3 200 nodes.
        output: Path of the ``.msh`` file to write. ``None`` writes a new
            temporary file (the caller removes it), so tests never touch the
            committed ``meshes/phantom.msh``.
        verbose: Print counts, bounding box, groups and mesh quality.

    Returns:
        The path of the written file.

    Raises:
        ValueError: If ``size`` is not positive.
        RuntimeError: If the geometry cannot be built or a group is empty.
    """
    if not size > 0:
        raise ValueError(f"size must be positive, got {size}")
    if output is None:
        fd, output = tempfile.mkstemp(prefix="phantom-", suffix=".msh")
        os.close(fd)
    with GmshSession("phantom", dict(_OPTIONS, **{"Mesh.MeshSizeMax": size})):
        return mesh_and_write(GROUPS, _build_geometry(), output, verbose)


def load_phantom(size: float = DEFAULT_SIZE, **load_options):
    """Mesh the phantom at ``size`` and load it as a `liverreg.Body`, leaving no file.

    Args:
        size: Target tetrahedron edge length in metres.
        **load_options: Passed to `liverreg.load_mesh`.

    Returns:
        The body (its zones from the mesh's groups).
    """
    import liverreg as lr

    path = build_phantom(size)
    try:
        return lr.load_mesh(path, **load_options)
    finally:
        os.unlink(path)  # build_phantom's temporary file: the body no longer needs it


#: where the demos' tool faces the anterior surface (in front of the right lobe, m)
TOOL = (-0.04, 0.2, 0.0)


def tool_patch(points, groups, tool=TOOL, radius: float = 0.02):
    """The zone a tool in front of the phantom touches: within ``radius`` of the point
    of the anterior (matching) surface nearest ``tool``, facing +y within 60 degrees.

    Args:
        points, groups: the mesh's nodes and surface groups (`liverreg.read_mesh_file`).

    Returns:
        (selector for ``loaded=``, the patch's centre).
    """
    import numpy as np

    import liverreg as lr

    anterior = np.unique(groups["matching"])
    near = anterior[np.argmin(np.linalg.norm(points[anterior] - np.asarray(tool), axis=1))]
    centre = points[near]
    return lr.Ball(tuple(centre), radius) & lr.NormalCone((0, 1, 0), 60.0), centre


def main(argv: list[str] | None = None) -> None:
    """Command line: build the phantom and print a short summary."""
    here = os.path.dirname(os.path.abspath(__file__))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=float, default=DEFAULT_SIZE,
                        help=f"target edge length in m (default {DEFAULT_SIZE})")
    parser.add_argument("--output", default=os.path.join(here, "phantom.msh"),
                        help="output .msh path (default: phantom.msh beside this script)")
    args = parser.parse_args(argv)
    path = build_phantom(args.size, args.output, verbose=True)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
