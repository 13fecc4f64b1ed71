"""Manufactured solutions: P1 converges at rate 2 in L2 and 1 in H1."""

from __future__ import annotations

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

import liverreg as lr
from liverreg import _compat

A = 0.05  # amplitude: large enough for the nonlinearity to matter, small enough for Newton


def u_exact(x, m):
    """A smooth field, written for both ufl (symbolic) and numpy (interpolation)."""
    return [A * m.sin(np.pi * x[0] / 2) * (1 + x[1]),
            A * x[0] ** 2 * m.cos(np.pi * x[2]),
            A * m.sin(np.pi * x[1]) * x[0]]


def errors(path, material):
    # u = u_exact on four faces, the exact traction on the faces x = l and z = l.
    # (With more Neumann faces the rates creep up to 2 only slowly on meshes this
    # size: the dual problem loses regularity where Dirichlet and Neumann faces
    # meet, and bending of P1 tetrahedra is pre-asymptotic.)
    points, tets, groups, tags = lr.read_mesh_file(path) if MPI.COMM_WORLD.rank == 0 else [None] * 4
    fixed = others = None
    if MPI.COMM_WORLD.rank == 0:
        fixed = np.concatenate([groups[k] for k in ("left", "front", "bottom", "back")])
        others = np.concatenate([groups[k] for k in ("right", "top")])
    body = lr.create_body(points, tets, fixed=fixed, loaded=others, groups=groups,
                          group_tags=tags)
    x = ufl.SpatialCoordinate(body.mesh)
    ue = ufl.as_vector(u_exact(x, ufl))
    P = material.first_piola(ufl.Identity(3) + ufl.grad(ue))
    N = ufl.FacetNormal(body.mesh)
    model = lr.ForwardModel(body, material, body_force=-ufl.div(P), traction=P * N,
                            dirichlet=lambda X: np.array(u_exact(X, np), dtype=float))
    u = model.solve()
    dx = ufl.dx(metadata={"quadrature_degree": 6})
    e = u - ue
    comm = body.comm
    l2 = np.sqrt(comm.allreduce(fem.assemble_scalar(_compat.form(ufl.inner(e, e) * dx)), MPI.SUM))
    h1 = np.sqrt(comm.allreduce(fem.assemble_scalar(
        _compat.form(ufl.inner(ufl.grad(e), ufl.grad(e)) * dx)), MPI.SUM))
    return l2, h1


@pytest.mark.parametrize("material", [lr.LinearElastic(1.0, 0.3), lr.NeoHookean(1.0, 0.3),
                                      lr.SaintVenantKirchhoff(1.0, 0.3)],
                         ids=["linear", "neohookean", "svk"])
def test_convergence_rates(box_mesh, material):
    hs = [0.125, 0.0625, 0.03125]
    errs = np.array([errors(box_mesh(0.5, 0.5, 0.5, h), material) for h in hs])
    rates = np.log(errs[:-1] / errs[1:]) / np.log(2)
    print(f"{type(material).__name__}: errors {errs.tolist()}, rates {rates.tolist()}")
    assert np.all(rates[:, 0] > 1.8), f"L2 rates {rates[:, 0]} (errors {errs[:, 0]})"
    assert np.all(rates[:, 1] > 0.85), f"H1 rates {rates[:, 1]} (errors {errs[:, 1]})"
