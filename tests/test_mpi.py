"""The same tests, and the same answers, under ``mpirun -n 2``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from mpi4py import MPI
from scenes import BOX

import liverreg as lr

pytestmark = [
    pytest.mark.mpi,
    pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="launches mpirun itself"),
    pytest.mark.skipif(shutil.which("mpirun") is None, reason="no mpirun on PATH"),
]

#: the files whose tests also run on two ranks
PARALLEL_FILES = ["test_gradient.py", "test_forward.py", "test_forward_mms.py", "test_misfit.py",
                  "test_surrogate.py",
                  "test_mesh.py", "test_recovery.py", "test_tracking.py",
                  "test_checks.py"]


def _run(args, timeout=900):
    # os.environ is the environment from before MPI_Init, which a child mpirun needs
    env = dict(os.environ)
    if os.geteuid() == 0:  # OpenMPI refuses root unless told twice (CI, containers)
        env.setdefault("OMPI_ALLOW_RUN_AS_ROOT", "1")
        env.setdefault("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
    env.setdefault("OMPI_MCA_rmaps_base_oversubscribe", "1")  # 2 ranks may exceed cores
    env.setdefault("PRTE_MCA_rmaps_default_mapping_policy", ":oversubscribe")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"),
                                         env.get("PYTHONPATH", "")])
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=timeout,
                          cwd=ROOT)


def test_suite_on_two_ranks():
    proc = _run(["mpirun", "-n", "2", sys.executable, "-m", "pytest", "-q", "-x",
                 "-p", "no:cacheprovider", *[f"tests/{f}" for f in PARALLEL_FILES]])
    assert proc.returncode == 0, proc.stdout[-5000:] + proc.stderr[-3000:]
    assert " passed" in proc.stdout


def test_same_answer_on_two_ranks(box_mesh, tmp_path):
    mesh = str(box_mesh(*BOX, 0.0125))
    script = str(ROOT / "tests" / "mpi_registration.py")
    serial = _run([sys.executable, script, mesh, str(tmp_path / "serial.npz")])
    assert serial.returncode == 0, serial.stderr[-3000:]
    par = _run(["mpirun", "-n", "2", sys.executable, script, mesh, str(tmp_path / "par.npz")])
    assert par.returncode == 0, par.stdout[-3000:] + par.stderr[-3000:]
    for name in ("linear", "neohookean"):
        a = np.load(tmp_path / f"serial-{name}.npz")
        b = np.load(tmp_path / f"par-{name}.npz")
        scale = np.abs(a["control"]).max()
        assert np.allclose(a["control"], b["control"], atol=1e-6 * scale), name
        assert np.allclose(a["force"], b["force"], rtol=1e-6), name
        assert np.allclose(a["displacement"], b["displacement"],
                           atol=1e-6 * np.abs(a["displacement"]).max()), name


def test_rank_zero_file_errors_reach_every_rank():
    # rank 0 alone writes; had its error stayed there, rank 1 would wait at the next
    # collective call for ever (a timeout here)
    proc = _run(["mpirun", "-n", "2", sys.executable, str(ROOT / "tests" / "mpi_root_errors.py")],
                timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = set(proc.stdout.split("\n"))
    for rank in (0, 1):
        for case, error in [("on_root", "NotADirectoryError"), ("checkpoint", "NotADirectoryError"),
                            ("forces_csv", "NotADirectoryError"),
                            ("write_xdmf", "FileExistsError"),
                            ("save_json", "NotADirectoryError"), ("tiny_mesh", "MeshError"),
                            ("interrupt", "KeyboardInterrupt"), ("unsendable", "RuntimeError")]:
            assert f"rank {rank}: {case} {error}" in lines, (case, proc.stdout)
        assert f"rank {rank}: value 41" in lines  # rank 0's answer on every rank
    assert "rank 0: unpicklable Unpicklable" in lines
    assert "rank 1: unpicklable RuntimeError" in lines


def test_register_with_pictures_on_two_ranks(box_mesh, tmp_path):
    """The pictures are rank 0's, the fields they show every rank's (a nodal control's
    traction is assembled, collectively): the run ends, the same as in serial."""
    from liverreg.synthetic import sample_on_triangles

    mesh = box_mesh(*BOX, 0.0125)
    points, tets, groups, _ = lr.read_mesh_file(mesh)
    cloud = sample_on_triangles(points, groups["top"], 300, np.random.default_rng(0))
    cloud[:, 2] += 1e-3 * np.exp(-((cloud[:, 0] - 0.075) / 0.02) ** 2)  # a bump near the patch
    np.savetxt(tmp_path / "cloud.txt", cloud)
    args = ["-m", "liverreg.cli", "register", "--mesh", mesh, "--fixed", "left", "--loaded",
            f"box:0.06,0.01,{BOX[2] - 1e-9},0.09,0.04,{BOX[2] + 1e-9}", "--matching", "top",
            "--cloud", tmp_path / "cloud.txt", "--control", "nodal", "--young", 5000,
            "--max-iter", 8, "--png", "--quiet"]
    serial = _run([sys.executable, *map(str, args), "--out", str(tmp_path / "serial")])
    assert serial.returncode == 0, serial.stderr[-3000:]
    par = _run(["mpirun", "-n", "2", sys.executable, *map(str, args), "--out",
                str(tmp_path / "par")], timeout=300)
    assert par.returncode == 0, par.stdout[-3000:] + par.stderr[-3000:]
    for png in ("registration.png", "convergence.png"):
        assert (tmp_path / "par" / png).stat().st_size > 10_000
    a, b = (lr.read_result(tmp_path / d)["report"] for d in ("serial", "par"))
    assert np.allclose(a["force"], b["force"], rtol=1e-6, atol=1e-9)


def test_synth_draws_the_same_case_on_two_ranks(tmp_path):
    """A seed draws one case however many ranks make it: the targets were drawn in the
    partition's cell order, which changes from run to run."""
    args = ["-m", "liverreg.cli", "synth", "--seed", "3", "--noise", "1", "--units", "mm",
            "--quiet"]
    serial = _run([sys.executable, *args, "--out", str(tmp_path / "serial")])
    assert serial.returncode == 0, serial.stderr[-3000:]
    par = _run(["mpirun", "-n", "2", sys.executable, *args, "--out", str(tmp_path / "par")],
               timeout=300)
    assert par.returncode == 0, par.stdout[-3000:] + par.stderr[-3000:]
    for f in ("targets.npy", "targets_true.npy"):
        a, b = (np.load(tmp_path / d / f) for d in ("serial", "par"))
        assert np.allclose(a, b, rtol=0, atol=1e-9), f  # (mm)
    a, b = (np.loadtxt(tmp_path / d / "cloud.xyz", skiprows=1) for d in ("serial", "par"))
    assert np.allclose(a, b, rtol=0, atol=1e-9)


def test_library_warnings_are_said_once_on_two_ranks(box_mesh, tmp_path):
    """A script under mpirun gets each of the library's warnings once, not once a rank."""
    script = tmp_path / "warn.py"
    script.write_text(
        "import logging, sys\nimport numpy as np\nimport liverreg as lr\n"
        "logging.basicConfig(format='%(name)s: %(message)s')\n"
        "body = lr.load_mesh(sys.argv[1])\n"
        "lr.checks.deformation_warnings(body.input_points, body.input_cells,\n"
        "                               np.ones((body.n_input, 3)), True)\n"
        "logging.getLogger('liverreg.sparse').warning('a note of the sparse layer')\n"
        "logging.getLogger('liverreg').error('an error: every rank says its own')\n")
    proc = _run(["mpirun", "-n", "2", sys.executable, str(script), str(box_mesh(*BOX, 0.025))],
                timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stderr.count("the largest displacement") == 1, proc.stderr
    assert proc.stderr.count("a note of the sparse layer") == 1, proc.stderr
    assert proc.stderr.count("every rank says its own") == 2, proc.stderr


def test_a_demo_runs_on_two_ranks(tmp_path):
    """The demos are scripts a user runs with mpirun too: the files are written once, by
    rank 0 (two ranks writing one HDF5 file failed on a lock and left the other waiting),
    and the summary printed once."""
    proc = _run(["mpirun", "-n", "2", sys.executable, str(ROOT / "demos" / "force_estimation.py"),
                 str(tmp_path / "force"), "--quick"], timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("median force error") == 1, proc.stdout
    rep = lr.read_result(tmp_path / "force")["report"]
    assert len(rep["forces"]) == 3 and max(rep["relative_error"]) < 0.1
    assert (tmp_path / "force" / "result.h5").stat().st_size > 0
