"""Against the published data of Mestdagh & Cotin (2022), read from ../shared (optional)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI

import liverreg as lr

pytestmark = pytest.mark.data


def _input_order_matrix(body, A):
    """A PETSc matrix over our dofs as a scipy matrix over input dofs (node, xyz)."""
    indptr, cols, vals = A.getValuesCSR()
    K = sp.csr_matrix((vals, cols, indptr), shape=A.getSize())
    perm = (3 * body.dof_input[:, None] + np.arange(3)).ravel()
    P = sp.csr_matrix((np.ones(len(perm)), (perm, np.arange(len(perm)))), shape=K.shape)
    return (P @ K @ P.T).tocsr()


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="compares one whole matrix")
def test_stiffness_matrix_matches_the_authors(data_dir):
    from dolfinx.fem import petsc as fem_petsc

    d = data_dir / "liver" / "mesh-default"
    theirs = sp.load_npz(d / "stiffness_matrix.npz").tocsr()
    fixed = np.load(d / "dirichlet-vertices.npy")
    body = lr.load_mesh(d / "liver.msh", fixed=fixed)
    model = lr.ForwardModel(body, lr.LinearElastic(20000.0, 0.45))
    scale = abs(theirs).max()
    # theirs is the stiffness before any Dirichlet row is touched
    A = fem_petsc.assemble_matrix(model._tangent)
    A.assemble()
    ours = _input_order_matrix(body, A)
    assert abs(ours - theirs).max() <= 1e-12 * scale
    # with the Dirichlet condition: the same free block, identity on the fixed rows
    ours_bc = _input_order_matrix(body, model._A)
    fd = (3 * fixed[:, None] + np.arange(3)).ravel()
    free = np.setdiff1d(np.arange(theirs.shape[0]), fd)
    assert abs((ours_bc - theirs)[free][:, free]).max() <= 1e-12 * scale
    identity = sp.identity(theirs.shape[0], format="csr")
    assert np.allclose(ours_bc[fd].toarray(), identity[fd].toarray())


def test_register_pc10_linear_s1(data_dir):
    mesh = data_dir / "liver" / "mesh-remeshed"
    seq = data_dir / "liver" / "sequences" / "linear" / "s1"
    body = lr.load_mesh(mesh / "liver.msh", fixed=mesh / "dirichlet-vertices.npy",
                        loaded=seq / "forces-vertices-remeshed.npy",
                        matching=mesh / "matching-triangles.npy")
    model = lr.ForwardModel(body, lr.LinearElastic(20000.0, 0.45))
    rf = lr.ReducedFunctional(model, lr.Control(body, "nodal"),
                              lr.Misfit(body, seq / "pointclouds" / "pc10.txt"))
    res = lr.minimize(rf, gtol=5e-4)
    truth = np.load(seq / "true-forces.npy")[10]
    err = np.linalg.norm(res.force - truth) / np.linalg.norm(truth)
    assert err < 0.15, f"force {res.force} vs {truth}: {err:.1%}"
    assert res.success, res.reason
