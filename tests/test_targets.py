"""Targets: P1 interpolation at interior points (exact for an affine field), TRE."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

import liverreg as lr
from liverreg.synthetic import input_tetrahedra, interior_points
from liverreg.targets import TargetInterpolator, barycentric_tet, tre

PHANTOM = ROOT / "meshes" / "phantom.msh"


@pytest.fixture(scope="module")
def body():
    return lr.load_mesh(PHANTOM)


def affine(x):
    A = np.array([[0.1, -0.3, 0.2], [0.05, 0.2, -0.1], [-0.2, 0.1, 0.3]])
    return x @ A.T + np.array([0.01, -0.02, 0.003])


def test_affine_field_is_interpolated_exactly(body):
    rng = np.random.default_rng(0)
    tets = input_tetrahedra(body)
    inside = interior_points(body.input_points, tets, 150, rng, depth=0.0)
    # nodes, and points just outside the surface (another mesh's targets may be)
    nodes = body.input_points[rng.choice(body.n_input, 20, replace=False)]
    centre = body.input_points.mean(axis=0)
    outside = body.zones["matching"].nodes[:10]
    outside = centre + 1.003 * (body.input_points[outside] - centre)
    targets = np.vstack([inside, nodes, outside])
    interp = TargetInterpolator(body, targets)
    values = interp.from_input_order(affine(body.input_points))
    assert np.abs(values - affine(targets)).max() < 1e-12
    assert not interp.outside[:170].any()
    assert interp.outside[170:].sum() >= 1  # some really are outside, and still exact
    u = body.function(affine(body.input_points))
    assert np.allclose(interp(u), values, atol=1e-15)
    assert np.allclose(interp.positions(affine(body.input_points)), targets + values)


def test_barycentric_and_tre():
    v = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]], dtype=float)
    lam = barycentric_tet(np.array([[0.1, 0.2, 0.3]]), v)
    assert np.allclose(lam, [[0.4, 0.1, 0.2, 0.3]])
    e = tre(np.zeros((3, 3)), np.array([[3.0, 4.0, 0.0], [0, 0, 1], [0, 0, 2]]))
    assert np.allclose(e.errors, [5, 1, 2])
    assert (e.mean, e.median, e.max) == pytest.approx((8 / 3, 2.0, 5.0))
    assert set(e.as_dict()) == {"mean", "std", "median", "max"}
    with pytest.raises(ValueError, match="same shape"):
        tre(np.zeros((3, 3)), np.zeros((2, 3)))


def test_bad_targets_are_refused(body):
    with pytest.raises(ValueError, match="targets"):
        TargetInterpolator(body, np.zeros((4, 2)))
    # in millimetres on a mesh in metres: far outside, not extrapolated
    inside = interior_points(body.input_points, input_tetrahedra(body), 5,
                             np.random.default_rng(1), depth=0.0)
    TargetInterpolator(body, inside)
    with pytest.raises(ValueError, match="frame and units"):
        TargetInterpolator(body, 1e3 * inside)
    # a few centimetres off (another frame): refused too, not extrapolated from a cell
    with pytest.raises(ValueError, match="boundary edges"):
        TargetInterpolator(body, inside + np.array([0.0, 0.0, 0.08]))


def near_outside(body) -> np.ndarray:
    """Points 2 to 12 mm outside the phantom's surface (its boundary edges: 7 mm)."""
    nodes = body.zones["matching"].nodes[::4]
    X = body.input_points[nodes]
    out = X - body.input_points.mean(axis=0)
    out /= np.linalg.norm(out, axis=1)[:, None]
    return X + np.linspace(0.002, 0.012, len(X))[:, None] * out


def quadratic(x):
    return np.column_stack([x[:, 0] ** 2, x[:, 1] * x[:, 2], np.sin(20 * x[:, 0])])


@pytest.mark.mpi
def test_targets_outside_are_extrapolated_from_a_cell_the_partition_does_not_choose(
        body, tmp_path):
    """The least-outside cell of a target outside the mesh is chosen among the same
    cells on any number of ranks: a non-affine field gives the same values."""
    import shutil
    import sys

    from mpi4py import MPI

    targets = near_outside(body)
    interp = TargetInterpolator(body, targets)
    assert interp.outside.all() and np.all(interp.distance_outside > 0)
    assert np.all(interp.distance_outside < 2 * interp.edge)
    values = interp.from_input_order(quadratic(body.input_points))
    if MPI.COMM_WORLD.size > 1 or shutil.which("mpirun") is None:
        return
    from test_mpi import _run

    np.save(tmp_path / "targets.npy", targets)
    np.save(tmp_path / "serial.npy", values)
    script = (
        "import sys, numpy as np, liverreg as lr\n"
        "from test_targets import PHANTOM, quadratic\n"
        "from liverreg.targets import TargetInterpolator\n"
        "body = lr.load_mesh(PHANTOM)\n"
        f"d = {str(tmp_path)!r}\n"
        "v = TargetInterpolator(body, np.load(d + '/targets.npy')).from_input_order("
        "quadratic(body.input_points))\n"
        "err = float(np.abs(v - np.load(d + '/serial.npy')).max())\n"
        "print('max difference', err)\n"
        "sys.exit(0 if err < 1e-12 else 1)\n")
    proc = _run(["mpirun", "-n", "2", sys.executable, "-c", script])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.mpi
def test_affine_field_on_two_ranks():
    import shutil
    import sys

    from mpi4py import MPI
    from test_mpi import _run

    if MPI.COMM_WORLD.size > 1:
        pytest.skip("launches mpirun itself")
    if shutil.which("mpirun") is None:
        pytest.skip("no mpirun on PATH")
    proc = _run(["mpirun", "-n", "2", sys.executable, "-m", "pytest", "-q", "-x",
                 "-p", "no:cacheprovider", "tests/test_targets.py", "-k", "exactly"])
    assert proc.returncode == 0, proc.stdout[-5000:] + proc.stderr[-3000:]
    assert "1 passed" in proc.stdout
