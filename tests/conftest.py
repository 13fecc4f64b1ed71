"""Shared fixtures: small gmsh meshes made on the fly, and the optional published data."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from mpi4py import MPI

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "meshes"))

#: The published data of Mestdagh & Cotin 2022, read in place (never copied here).
DATA = Path(os.environ.get("LIVERREG_DATA", ROOT.parent / "shared" / "data" / "mestdagh2022"))


def _build(kind: str, tmp_dir: Path, *args) -> Path:
    """Build a gmsh mesh on rank 0 (gmsh is serial) and share its path, or its error."""
    comm = MPI.COMM_WORLD
    path = tmp_dir / f"{kind}-{'-'.join(map(str, args))}.msh"
    error = None
    if comm.rank == 0 and not path.exists():
        try:
            if kind == "box":
                from box import build_box

                build_box(*args, output=str(path))
            else:
                from sphere_cap import build_sphere_cap

                build_sphere_cap(*args, output=str(path))
        except Exception as e:  # every rank must raise, or the others wait forever
            error = RuntimeError(f"building the {kind} mesh {args} failed: {e!r}")
    error = comm.bcast(error, root=0)
    if error is not None:
        raise error
    return path


@pytest.fixture(scope="session")
def mesh_dir(tmp_path_factory) -> Path:
    comm = MPI.COMM_WORLD
    d = str(tmp_path_factory.mktemp("meshes")) if comm.rank == 0 else None
    return Path(comm.bcast(d, root=0))


@pytest.fixture(scope="session")
def box_mesh(mesh_dir):
    """Factory: box_mesh(lx, ly, lz, h) -> path of a gmsh box mesh."""
    return lambda lx=1.0, ly=0.5, lz=0.5, h=0.125: _build("box", mesh_dir, lx, ly, lz, h)


@pytest.fixture(scope="session")
def cap_mesh(mesh_dir):
    """Factory: cap_mesh(radius, cut_height, h) -> path of a truncated ball mesh."""
    return lambda radius=0.05, cut=-0.02, h=0.012: _build("cap", mesh_dir, radius, cut, h)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The published data folder; the test is skipped, saying so, when it is absent."""
    if not (DATA / "liver").is_dir():
        pytest.skip(f"published data not found at {DATA} (set LIVERREG_DATA); optional test")
    return DATA
