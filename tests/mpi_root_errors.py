"""Run under mpirun: rank 0's file errors reach every rank (none waits for ever).

Rank 0 prints one line per rank and case: ``rank R: CASE ErrorType``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
from mpi4py import MPI

import liverreg as lr
from liverreg import io, results

comm = MPI.COMM_WORLD
base = Path(comm.bcast(tempfile.mkdtemp() if comm.rank == 0 else None, root=0))
blocker = base / "a-file"  # a file where a folder is wanted: every write under it fails
if comm.rank == 0:
    blocker.write_text("x")
comm.barrier()


class Unpicklable(Exception):
    def __init__(self, what, extra):  # two arguments: pickle rebuilds it with one
        super().__init__(what)
        self.extra = extra


def fail():
    raise Unpicklable("cannot", lambda: 0)


def _interrupt():
    raise KeyboardInterrupt


# a unit cube of 4 x 4 x 4 cells, 6 tetrahedra each: cells on both ranks
n = 4
ijk = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)


def node(i, j, k):
    return (i * (n + 1) + j) * (n + 1) + k


corners = [node(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
base_cell = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7],
                      [0, 4, 6, 7]])
offsets = np.array([node(i, j, k) for i in range(n) for j in range(n) for k in range(n)])
tets = (np.asarray(corners)[base_cell][None] + offsets[:, None, None]).reshape(-1, 4)
x = ijk / n
e = x[tets[:, 1:]] - x[tets[:, :1]]
flip = np.linalg.det(e) < 0
tets[flip, :2] = tets[flip, 1::-1]  # one orientation for all
body = lr.create_body(x, tets, comm=comm)
cases = {
    "on_root": lambda: results.on_root(comm, open, blocker / "x", "w"),
    "unpicklable": lambda: results.on_root(comm, fail),
    "checkpoint": lambda: results.Checkpoint(blocker),
    "forces_csv": lambda: results.ForcesCSV(blocker / "forces.csv"),
    "write_xdmf": lambda: io.write_xdmf(blocker / "m.xdmf", body),
    "save_json": lambda: results.on_root(comm, results.save_json, blocker / "r.json", {}),
    # (not rank 0's, but of the same kind: one tetrahedron leaves a rank without a cell)
    "interrupt": lambda: results.on_root(comm, _interrupt),
    "unsendable": lambda: results.on_root(comm, lambda: (lambda: 0)),  # a value unpickled
    "tiny_mesh": lambda: lr.create_body(np.eye(4, 3, -1), np.array([[0, 1, 2, 3]]), comm=comm),
}
said = []
for name, case in cases.items():
    try:
        case()
        said.append(f"rank {comm.rank}: {name} no error")
    except BaseException as e:  # noqa: BLE001 - the type is what is printed
        said.append(f"rank {comm.rank}: {name} {type(e).__name__}")
said.append(f"rank {comm.rank}: value {results.on_root(comm, lambda: comm.rank + 41)}")
for lines in comm.gather(said, root=0) or []:
    print("\n".join(lines), flush=True)
sys.exit(0)
