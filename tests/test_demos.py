"""The demos run, with small settings, through ``liverreg demo`` (what ``make demo`` runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

pytestmark = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="runs the demos in processes")


def _demo(tmp_path, *names):
    """`liverreg demo NAMES --quick` into tmp_path; the finished process."""
    exe = Path(sys.executable).with_name("liverreg")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "liverreg.cli"]
    proc = subprocess.run(cmd + ["demo", *names, "--quick", "--out", str(tmp_path)],
                          capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def test_force_demos(tmp_path):
    proc = _demo(tmp_path, "force", "hyperelastic")
    for name, steps in (("force", 3), ("hyperelastic", 2)):
        d = tmp_path / name
        s = json.loads((d / "report.json").read_text())
        assert s["steps"] == steps and all(s["converged"])
        truth, forces = np.array(s["truth"]), np.array(s["forces"])
        # 0.5 mm of noise: the last (largest) force within 25 %
        assert np.linalg.norm(forces[-1] - truth[-1]) < 0.25 * np.linalg.norm(truth[-1]), name
        for f in ("forces.png", "registration.png", "result.xdmf", "result.h5", "forces.csv"):
            assert (d / f).stat().st_size > 0, (name, f)
    assert "median force error" in proc.stdout and "neo-Hookean" in proc.stdout
    assert "pictures and ParaView files" in proc.stdout
    # a second run replaces the first (make demo, run twice)
    first = (tmp_path / "force" / "report.json").stat().st_mtime_ns
    _demo(tmp_path, "force")
    assert (tmp_path / "force" / "report.json").stat().st_mtime_ns != first


def test_sparse_and_forward_demos(tmp_path):
    proc = _demo(tmp_path, "sparse", "forward")
    assert "rigid ICP only: TRE" in proc.stdout and "rigid + elastic: TRE" in proc.stdout
    for png in ("sparse_registration.png", "sparse_aligned.png"):
        assert (tmp_path / "sparse" / png).stat().st_size > 0
    e = json.loads((tmp_path / "sparse" / "tre.json").read_text())["tre_mean_m"]
    # aligned, the elastic stage beats rigid-only; misaligned, not worse on this case
    # (with dolfinx 0.5 it goes on and gains; 0.9 draws another case from the seed, on
    # which it stops at the rigid fit)
    assert e["aligned elastic"] < 0.7 * e["aligned rigid"], e
    assert e["rigid+elastic"] <= e["rigid"] * (1 + 1e-9), e
    u = np.load(tmp_path / "forward" / "phantom_displacement.npy")
    assert u.ndim == 2 and u.shape[1] == 3 and 1e-3 < np.abs(u).max() < 0.05  # about 1 cm
