"""Structured tetrahedral mesh of a box, for convergence tests.

The box is [0, lx] x [0, ly] x [0, lz] (metres). It is meshed as a
transfinite grid of round(l/h) cells per side, each cell split into
tetrahedra the same way, so halving ``h`` multiplies the number of
tetrahedra by exactly 8 whenever the side lengths are multiples of ``h``.

Physical groups: volume ``body``; surfaces ``left`` (x = 0), ``right``
(x = lx), ``front`` (y = 0), ``back`` (y = ly), ``bottom`` (z = 0) and
``top`` (z = lz). Tags are in ``GROUPS``.

Run ``/usr/bin/python3 meshes/box.py --lx 1 --ly 1 --lz 1 --size 0.25 --output box.msh``.
"""

from __future__ import annotations

import argparse
import os
import sys

import gmsh

# The shared helpers live next to this file; make them importable however
# this file is loaded (as a script, a module of the folder, or by path).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gmshtools import BASE_OPTIONS, GmshSession, mesh_and_write  # noqa: E402

#: Physical group name -> (dimension, tag).
GROUPS: dict[str, tuple[int, int]] = {
    "body": (3, 1),
    "left": (2, 2),
    "right": (2, 3),
    "front": (2, 4),
    "back": (2, 5),
    "bottom": (2, 6),
    "top": (2, 7),
}


#: Diagonal pattern of the face triangles. gmsh's transfinite volume cuts
#: every cell into 6 tetrahedra the same way, and only the "Left" pattern of
#: the faces matches it (others leave face triangles that are not faces of
#: any tetrahedron).
ARRANGEMENT = "Left"


def cells_per_side(length: float, h: float) -> int:
    """Number of grid cells along a side: the nearest integer to length/h, at least 1."""
    return max(1, round(length / h))


def build_box(lx: float, ly: float, lz: float, h: float, output: str, *,
              verbose: bool = False) -> str:
    """Mesh the box [0, lx] x [0, ly] x [0, lz] with linear tetrahedra.

    Args:
        lx: Length along x (m).
        ly: Length along y (m).
        lz: Length along z (m).
        h: Target cell size (m); each side gets round(l/h) cells.
        output: Path of the MSH 4.1 ASCII file to write.
        verbose: Print counts, groups and mesh quality.

    Returns:
        The path of the written file.
    """
    with GmshSession("box", BASE_OPTIONS):
        occ = gmsh.model.occ
        vol = occ.addBox(0, 0, 0, lx, ly, lz)
        occ.synchronize()
        lengths = (lx, ly, lz)
        # Transfinite curves: each edge of the box is parallel to one axis;
        # its number of nodes depends only on that axis, so opposite faces
        # and the volume get matching grids.
        for _, curve in gmsh.model.getEntities(1):
            bb = gmsh.model.getBoundingBox(1, curve)
            axis = max(range(3), key=lambda i: bb[i + 3] - bb[i])
            gmsh.model.mesh.setTransfiniteCurve(curve, cells_per_side(lengths[axis], h) + 1)
        entities: dict[str, list[int]] = {"body": [vol]}
        tol = 1e-9 * max(lengths)
        for _, surf in gmsh.model.getEntities(2):
            gmsh.model.mesh.setTransfiniteSurface(surf, ARRANGEMENT)
            x, y, z = gmsh.model.occ.getCenterOfMass(2, surf)
            for name, value, target in (("left", x, 0.0), ("right", x, lx), ("front", y, 0.0),
                                        ("back", y, ly), ("bottom", z, 0.0), ("top", z, lz)):
                if abs(value - target) < tol:
                    entities[name] = [surf]
        gmsh.model.mesh.setTransfiniteVolume(vol)  # no recombination: tetrahedra
        return mesh_and_write(GROUPS, entities, output, verbose)


def main(argv: list[str] | None = None) -> None:
    """Command line: mesh a box and print a summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lx", type=float, default=1.0, help="length along x (default 1)")
    parser.add_argument("--ly", type=float, default=1.0, help="length along y (default 1)")
    parser.add_argument("--lz", type=float, default=1.0, help="length along z (default 1)")
    parser.add_argument("--size", type=float, default=0.25, help="cell size h (default 0.25)")
    parser.add_argument("--output", default="box.msh", help="output .msh path (default box.msh)")
    args = parser.parse_args(argv)
    path = build_box(args.lx, args.ly, args.lz, args.size, args.output, verbose=True)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
