"""Tetrahedral mesh of a ball truncated by a plane, for tests.

The body is the ball of radius ``radius`` centred at the origin, cut by the
plane z = cut_height; the part below the plane is kept (-radius < cut_height
< radius). Units are whatever the caller uses (metres in this project).

Physical groups: volume ``body``; surfaces ``flat`` (the planar disc at z =
cut_height) and ``cap`` (the spherical surface). Tags are in ``GROUPS``.

Run ``/usr/bin/python3 meshes/sphere_cap.py --radius 1 --cut-height 0.5 --size 0.2
--output cap.msh``.
"""

from __future__ import annotations

import argparse
import math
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
    "flat": (2, 2),
    "cap": (2, 3),
}


def build_sphere_cap(radius: float, cut_height: float, h: float, output: str, *,
                     verbose: bool = False) -> str:
    """Mesh the ball of ``radius`` below the plane z = ``cut_height``.

    Args:
        radius: Ball radius.
        cut_height: Height of the cutting plane, strictly between -radius and radius.
        h: Target tetrahedron edge length.
        output: Path of the MSH 4.1 ASCII file to write.
        verbose: Print counts, groups and mesh quality.

    Returns:
        The path of the written file.

    Raises:
        ValueError: If the plane does not cut the ball.
    """
    if not -radius < cut_height < radius:
        raise ValueError(f"cut_height {cut_height} must lie in (-{radius}, {radius})")
    options = dict(BASE_OPTIONS, **{"Mesh.MeshSizeMax": h, "Mesh.MeshSizeMin": 0,
                                    "Mesh.Optimize": 1})
    with GmshSession("sphere_cap", options):
        occ = gmsh.model.occ
        # OCC builds the truncated ball directly: a sphere limited in latitude
        # to [-pi/2, asin(cut/radius)], its top a flat disc. No boolean needed.
        vol = occ.addSphere(0, 0, 0, radius, -1, -math.pi / 2, math.asin(cut_height / radius))
        occ.synchronize()
        entities: dict[str, list[int]] = {"body": [vol], "flat": [], "cap": []}
        for _, surf in gmsh.model.getBoundary([(3, vol)], oriented=False):
            kind = "flat" if gmsh.model.getType(2, surf) == "Plane" else "cap"
            entities[kind].append(surf)
        return mesh_and_write(GROUPS, entities, output, verbose)


def main(argv: list[str] | None = None) -> None:
    """Command line: mesh a truncated ball and print a summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--radius", type=float, default=1.0, help="ball radius (default 1)")
    parser.add_argument("--cut-height", type=float, default=0.5,
                        help="z of the cutting plane (default 0.5)")
    parser.add_argument("--size", type=float, default=0.2, help="edge length h (default 0.2)")
    parser.add_argument("--output", default="sphere_cap.msh",
                        help="output .msh path (default sphere_cap.msh)")
    args = parser.parse_args(argv)
    path = build_sphere_cap(args.radius, args.cut_height, args.size, args.output, verbose=True)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
