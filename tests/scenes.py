"""Small synthetic registration scenes shared by the tests (a clamped box beam)."""

from __future__ import annotations

import numpy as np

import liverreg as lr

#: a 10 x 5 x 5 cm beam clamped at x = 0, pulled on a patch of its top face
BOX = (0.1, 0.05, 0.05)
PATCH = lr.Box((0.06, 0.01, BOX[2] - 1e-9), (0.09, 0.04, BOX[2] + 1e-9))
MATERIALS = {
    "linear": lr.LinearElastic(5000.0, 0.45),
    "svk": lr.SaintVenantKirchhoff(5000.0, 0.45),
    "neohookean": lr.NeoHookean(5000.0, 0.45),
}


def make_body(path, matching="top"):
    return lr.load_mesh(path, fixed="left", loaded=PATCH, matching=matching)


def observed_cloud(body, model, control, c_true, n_per_triangle=1, seed=0, fraction=1.0):
    """Points on the deformed matching surface under the true control (no noise).

    ``fraction`` < 1 keeps only the triangles on the x < fraction * length side.
    """
    model.solve(control.load(c_true))
    u = body.to_input_order(model.u.x.array.reshape(-1, 3))
    x = body.input_points + u
    tris = body.zones["matching"].triangles
    centre = body.input_points[tris].mean(axis=1)
    tris = tris[centre[:, 0] <= fraction * BOX[0] + 1e-12]
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n_per_triangle):
        w = rng.dirichlet(np.ones(3), size=len(tris))
        pts.append(np.einsum("ij,ijk->ik", w, x[tris]))
    return np.concatenate(pts)


def true_traction(control, value=(0.0, 0.0, 200.0)):
    """A uniform traction (Pa) on the patch, as a control of either inner product."""
    if control.inner_product == "l2":
        return control.uniform(value)
    # the nodal forces of that traction: the l2 control's load on the same nodes
    l2 = lr.Control(control.body, "l2")
    f = l2.nodal_forces(l2.uniform(value))
    return f[control.nodes].ravel()
