"""Run one registration and save its control and force (used by test_mpi.py).

Usage: [mpirun -n N] python tests/mpi_registration.py MESH OUT.npz
"""

import sys

import numpy as np
from mpi4py import MPI
from scenes import MATERIALS, make_body, observed_cloud, true_traction

import liverreg as lr

mesh, out = sys.argv[1], sys.argv[2]
body = make_body(mesh)
for name in ("linear", "neohookean"):
    model = lr.ForwardModel(body, MATERIALS[name])
    control = lr.Control(body, "l2")
    cloud = observed_cloud(body, model, control, true_traction(control, (0.0, 80.0, 300.0)),
                           fraction=0.7)
    model.solve(control.load(np.zeros(control.size)))
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud), reduced_operator=False)
    res = lr.minimize(rf, gtol=1e-6, maxiter=100)
    if MPI.COMM_WORLD.rank == 0:
        np.savez(out.replace(".npz", f"-{name}.npz"), control=res.control, force=res.force,
                 displacement=res.displacement, iterations=res.iterations)
