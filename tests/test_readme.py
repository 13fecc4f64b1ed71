"""The README's Python example runs as printed, and the demos run."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from mpi4py import MPI


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "the README has no python example"
    return blocks[0]


def test_readme_example(data_dir, monkeypatch):
    code = _readme_example().replace('"../shared/data/mestdagh2022/', f'"{data_dir}/')
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 20
    ns: dict = {}
    monkeypatch.chdir(ROOT)
    exec(compile(code, "README.md", "exec"), ns)
    truth = np.load(data_dir / "liver/sequences/linear/s1/true-forces.npy")[10]
    assert np.linalg.norm(ns["result"].force - truth) < 0.15 * np.linalg.norm(truth)
    assert ns["u"].shape == (3829, 3)
    printed = re.search(r"about \[(.*?)\]", code).group(1)
    assert np.allclose(ns["result"].force, np.array(printed.split(), float), atol=0.01)


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="runs the demo in its own process")
def test_forward_demo_runs(tmp_path):
    # a fresh process, as `liverreg demo forward` runs it
    env = dict(os.environ)  # the environment before MPI_Init touched it
    proc = subprocess.run([sys.executable, str(ROOT / "demos" / "forward_phantom.py"),
                           str(tmp_path)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    disp = np.load(tmp_path / "phantom_displacement.npy")
    assert np.all(np.isfinite(disp)) and np.abs(disp).max() > 1e-3
    for name in ("phantom_neohookean.xdmf", "phantom_linear.xdmf", "phantom_deformed.vtu"):
        assert (tmp_path / name).stat().st_size > 0
    assert "resultant force" in proc.stdout


