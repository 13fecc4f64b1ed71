# %% [markdown]
# # Forward demo: a tool presses on the phantom liver
#
# The phantom (`meshes/phantom.msh`, made by `meshes/phantom.py`) is held on its
# "fixed" zone. A traction pushes on a small patch of the anterior surface, the
# way a laparoscopic tool would, and we solve the static equilibrium with a
# compressible neo-Hookean law and with linear elasticity, then write the results
# for ParaView. Run: `liverreg demo forward` (or
# `.venv/bin/python demos/forward_phantom.py [OUTDIR]`).

# %%
import argparse
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
from mpi4py import MPI

import liverreg as lr
from liverreg.io import write_deformed_mesh, write_xdmf
from liverreg.results import on_root

say = partial(on_root, MPI.COMM_WORLD, print)  # print on rank 0: it runs under mpirun too

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "meshes"))
from phantom import tool_patch  # noqa: E402

cli = argparse.ArgumentParser(description="Forward solves on the phantom, for ParaView.")
cli.add_argument("out", nargs="?", type=Path, default=ROOT / "output",
                 help=f"output folder (default {ROOT / 'output'})")
cli.add_argument("--quick", action="store_true", help="accepted; this demo is quick anyway")
out = cli.parse_args().out

# %% [markdown]
# The patch: anterior boundary triangles (outward normal within 60 degrees of
# +y) within 2 cm of the point of the anterior surface that faces a tool held
# in front of the right lobe.

# %%
mesh_file = ROOT / "meshes" / "phantom.msh"
points, tets, groups, _ = lr.read_mesh_file(mesh_file)
patch, centre = tool_patch(points, groups)
body = lr.load_mesh(mesh_file, fixed="fixed", loaded=patch, matching="matching")
say(f"phantom: {body.n_input} nodes, patch of {len(body.zones['loaded'].nodes)} nodes "
      f"around {np.round(centre, 3)} m")

# %% [markdown]
# A traction of 150 Pa, pressing inwards (-y) and pulling down (-z) a little.

# %%
traction = np.array([0.0, -150.0, -50.0])
fields = {}
for name, material in [("neohookean", lr.NeoHookean(4500.0, 0.45)),
                       ("linear", lr.LinearElastic(4500.0, 0.45))]:
    model = lr.ForwardModel(body, material)
    control = lr.Control(body, "l2")
    c = control.uniform(traction)
    t0 = time.perf_counter()
    u = model.solve(control.load(c))
    elapsed = time.perf_counter() - t0
    disp = body.to_input_order(u.x.array.reshape(-1, 3))
    fields[name] = disp
    say(f"{name:>10}: resultant force {np.round(control.resultant(c), 3)} N, "
          f"max displacement {1e3 * np.nanmax(np.linalg.norm(disp, axis=1)):.2f} mm, "
          f"solved in {elapsed:.2f} s")
    u.name = f"displacement_{name}"
    write_xdmf(out / f"phantom_{name}.xdmf", body, u)

# %%
write_deformed_mesh(out / "phantom_deformed.vtu", body, fields["neohookean"], tets,
                    point_data={"displacement_linear": np.nan_to_num(fields["linear"])})
on_root(body.comm, np.save, out / "phantom_displacement.npy", fields["neohookean"])
gap = np.nanmax(np.linalg.norm(fields["neohookean"] - fields["linear"], axis=1))
say(f"largest neo-Hookean vs linear difference: {1e3 * gap:.2f} mm")
say(f"wrote {out}/phantom_*.xdmf (ParaView: Warp By Vector), phantom_deformed.vtu, "
      "phantom_displacement.npy (input node order)")
