"""Writing results: ParaView files and plain arrays in the input node order."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from dolfinx import fem
from dolfinx.io import XDMFFile

from . import _compat
from .mesh import Body


def write_xdmf(path: str | os.PathLike, body: Body, *functions: fem.Function) -> Path:
    """Write the reference mesh, its zone tags and P1 fields to XDMF (ParaView).

    The facet tags are a bit mask of `liverreg.mesh.ZONE_BITS`; in ParaView, "Warp
    By Vector" with the displacement shows the deformed body.
    """
    path = Path(path)
    if body.comm.rank == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
    body.comm.barrier()
    with XDMFFile(body.comm, str(path), "w") as f:
        f.write_mesh(body.mesh)
        body.facet_tags.name = "zones"
        _compat.write_meshtags(f, body.facet_tags, body.mesh)
        for u in functions:
            f.write_function(u)
    return path


def write_deformed_mesh(path: str | os.PathLike, body: Body, displacement: np.ndarray,
                        tets: np.ndarray, point_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write the deformed mesh in the input node order with meshio (rank 0 writes).

    Args:
        displacement: (n_input, 3) in input order, e.g. `Body.to_input_order`.
        tets: (c, 4) input tetrahedra.
        point_data: more (n_input, k) fields to attach.
    """
    import meshio

    displacement = np.asarray(displacement, dtype=float)
    if displacement.shape != (body.n_input, 3):
        raise ValueError(f"displacement must be ({body.n_input}, 3), got {displacement.shape}")
    path = Path(path)
    if body.comm.rank == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {"displacement": np.nan_to_num(displacement)}
        data.update(point_data or {})
        meshio.write(path, meshio.Mesh(body.input_points + data["displacement"],
                                       [("tetra", np.asarray(tets))], point_data=data))
    body.comm.barrier()
    return path
