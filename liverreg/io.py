"""Writing results: ParaView files and plain arrays in the input node order.

Both writers go through meshio, in the node order of the input mesh file, so that
``meshio.read`` gives the fields back in that order (dolfinx's own XDMFFile writes
its partition's order, which a script cannot map back). Rank 0 writes (an error there
is raised on every rank). For a
whole registration result see `liverreg.results.save_result`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from dolfinx import fem

from .mesh import Body
from .results import on_root, write_mesh_xdmf, zone_field


def write_xdmf(path: str | os.PathLike, body: Body, *functions: fem.Function,
               tets: np.ndarray | None = None) -> Path:
    """Write the reference mesh, its zones and P1 fields to XDMF + HDF5 (ParaView).

    Every node carries ``zones``, a bit mask of `liverreg.mesh.ZONE_BITS`, and
    each function under its name; in ParaView (Xdmf3 reader), "Warp By Vector"
    with a displacement shows the deformed body. Collective.

    Args:
        functions: P1 fields of the body (e.g. `ForwardModel.u`).
        tets: the tetrahedra (c, 4) to write; the input file's (`Body.input_cells`)
            when None.
    """
    path = Path(path)
    tets = body.input_cells if tets is None else np.asarray(tets)
    data = {"zones": zone_field(body)}
    for u in functions:
        bs = u.function_space.dofmap.index_map_bs
        data[u.name] = body.to_input_order(u.x.array.reshape(-1, bs), fill=0.0)
    def write():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_mesh_xdmf(path, body.input_points, tets, data)
    on_root(body.comm, write)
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
    def write():
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {"displacement": np.nan_to_num(displacement)}
        data.update(point_data or {})
        meshio.write(path, meshio.Mesh(body.input_points + data["displacement"],
                                       [("tetra", np.asarray(tets))], point_data=data))
    on_root(body.comm, write)
    return path
