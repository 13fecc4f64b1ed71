# %% [markdown]
# # Force estimation with a hyperelastic model
#
# The force demo (`force_estimation.py`) with a compressible neo-Hookean law, both
# for the truth and for the registration: every evaluation is now a Newton solve
# plus an adjoint solve, warm-started from the previous state, and the tracker's
# Gauss-Newton first step keeps L-BFGS-B's first trial at the scale of the force.
# A coarser phantom (gmsh, edge length 13 mm, about 860 nodes) keeps the twenty-odd
# Newton solves per frame within the demo's minute.
#
# Run: `.venv/bin/python demos/hyperelastic.py [OUTDIR] [--quick]` (or
# `liverreg demo hyperelastic`).

# %%
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "meshes"))
import force_estimation  # noqa: E402
from phantom import build_phantom  # noqa: E402

import liverreg as lr  # noqa: E402

# %%
if __name__ == "__main__":
    args = force_estimation.arguments("Force estimation on the phantom, neo-Hookean model.",
                                      force_estimation.ROOT / "output" / "hyperelastic")
    mesh = build_phantom(0.013)  # a temporary .msh
    try:
        force_estimation.run(args.out, lr.NeoHookean(4500.0, 0.45), steps=2 if args.quick else 10,
                             label="neo-Hookean", mesh=mesh)
    finally:
        Path(mesh).unlink(missing_ok=True)
