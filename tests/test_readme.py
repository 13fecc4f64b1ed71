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


def test_readme_tracking_example(data_dir, monkeypatch):
    """The README's tracking block runs as written after its first block, over the 50
    published clouds of linear s1, to the paper's accuracy; ``lr.track`` gives the same
    forces as the loop."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    code = next(b for b in blocks if "lr.Tracker(" in b)
    first = _readme_example().replace('"../shared/data/mestdagh2022/', f'"{data_dir}/')
    ns: dict = {}
    monkeypatch.chdir(ROOT)
    exec(compile(first + code, "README.md", "exec"), ns)
    truth = np.load(data_dir / "liver/sequences/linear/s1/true-forces.npy")
    steps, tracked = ns["steps"], ns["tracker"].steps
    assert len(steps) == len(tracked) == len(truth) == 50
    err = [np.linalg.norm(s.force - f) / np.linalg.norm(f)
           for s, f in zip(steps, truth, strict=True)]
    assert np.mean(err) < 0.1 and all(s.converged for s in steps), np.mean(err)
    assert np.allclose([s.force for s in steps], [s.force for s in tracked], rtol=1e-8)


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




@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="synth writes the case in its own process")
def test_readme_sparse_python_example(tmp_path, monkeypatch):
    """The README's sparse-data Python example runs as written on the case its quick start
    draws (`liverreg synth --seed 3 ...`), and its target errors beat no registration."""
    from liverreg import cli

    text = (ROOT / "README.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S)
                if "SparseRegistration" in b)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "meshes").symlink_to(ROOT / "meshes")
    assert cli.main(["synth", "--seed", "3", "--noise", "1", "--misalign", "--units", "mm",
                     "--out", "case", "--quiet"]) == 0
    ns: dict = {}
    exec(compile("import liverreg as lr\n" + code, "README.md", "exec"), ns)
    res, tre = ns["res"], ns["tre"]
    none = ns["lr"].tre(ns["case"].targets, ns["case"].targets_true)
    assert res.positions.shape == (res.displacement.shape[0], 3)
    assert np.isfinite(tre.mean) and tre.mean < 0.5 * none.mean, (tre.mean, none.mean)
