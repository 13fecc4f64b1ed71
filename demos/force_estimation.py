# %% [markdown]
# # Force estimation: a tool pulls on the phantom liver, frame after frame
#
# A laparoscopic tool grasps a small patch of the anterior surface of the phantom
# (`meshes/phantom.msh`) and pulls it out and down over 10 frames. For each frame
# a camera gives a noisy point cloud of the anterior surface (the patch itself is
# hidden by the tool). `liverreg.Tracker` registers the model onto each cloud,
# warm-started from the frame before, and so estimates the pulling force; we
# compare it with the truth.
#
# The clouds are synthetic: the true deformation is computed with the same model
# (linear elasticity here, neo-Hookean in `hyperelastic.py`), then sampled and
# perturbed with 0.5 mm of Gaussian noise.
#
# Run: `.venv/bin/python demos/force_estimation.py [OUTDIR] [--quick]` (or
# `liverreg demo force`).

# %%
from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
from mpi4py import MPI

import liverreg as lr
from liverreg import plots, results
from liverreg.zones import boundary_triangles

ROOT = Path(__file__).resolve().parents[1]
MESH = ROOT / "meshes" / "phantom.msh"
#: print on rank 0 (collective): the demos run under mpirun too
say = partial(results.on_root, MPI.COMM_WORLD, print)
sys.path.insert(0, str(ROOT / "meshes"))
from phantom import tool_patch  # noqa: E402

# %% [markdown]
# The scene: the phantom is held on its `fixed` zone; the camera sees the
# `matching` (anterior) surface; the tool's patch is the anterior boundary within
# 2 cm of the point facing the tool, with outward normals within 60 degrees of +y.


# %%
def scene(material: lr.Material, mesh=MESH):
    points, tets, groups, _ = lr.read_mesh_file(mesh)
    patch, _ = tool_patch(points, groups)
    body = lr.load_mesh(mesh, fixed="fixed", loaded=patch, matching="matching")
    model = lr.ForwardModel(body, material)
    control = lr.Control(body, "l2")
    return body, tets, model, control


# %% [markdown]
# The truth: a uniform traction on the patch growing linearly to 400 Pa outwards
# (+y) and 200 Pa downwards (-z) over the frames; each cloud samples the deformed
# anterior surface outside the patch, one point per triangle, with noise.


# %%
def synthetic_clouds(body, model, control, steps: int, noise: float = 5e-4, seed: int = 0):
    rng = np.random.default_rng(seed)
    tris = body.zones["matching"].triangles
    hidden = np.isin(tris, body.zones["loaded"].nodes).any(axis=1)  # the tool hides its patch
    tris = tris[~hidden]
    clouds, truth = [], []
    for k in range(1, steps + 1):
        c = control.uniform(np.array([0.0, 400.0, -200.0]) * k / steps)
        u = body.to_input_order(model.solve(control.load(c)).x.array.reshape(-1, 3))
        x = body.input_points + u
        w = rng.dirichlet(np.ones(3), size=len(tris))
        cloud = np.einsum("ij,ijk->ik", w, x[tris]) + rng.normal(scale=noise, size=(len(tris), 3))
        clouds.append(cloud)
        truth.append(control.resultant(c))
    model.solve(None)  # forget the true state: the tracker starts from rest
    return clouds, np.array(truth)


# %% [markdown]
# Tracking: one `Tracker` for the sequence (the factorisation and the model's
# response on the matching surface are computed once), one `update` per frame.


# %%
def run(out: Path, material: lr.Material, steps: int = 10, label: str = "linear",
        mesh=MESH) -> dict:
    out = Path(out)
    t0 = time.perf_counter()
    body, tets, model, control = scene(material, mesh)
    clouds, truth = synthetic_clouds(body, model, control, steps)
    t_setup = time.perf_counter() - t0
    tracker = lr.Tracker(model, control)
    with results.output_dir(out, force=True) as tmp:
        csv = results.ForcesCSV(tmp / "forces.csv")
        fields = []
        for cloud in clouds:
            s = tracker.update(cloud)
            csv.append(s.step, s.force, s.evaluations, s.iterations, s.time, s.misfit,
                       s.converged)
            fields.append({"displacement": np.nan_to_num(s.displacement),
                           "nodal_forces": s.nodal_forces,
                           "traction": results.traction_field(control, s.control)})
        forces = np.array([s.force for s in tracker.steps])
        last = tracker.steps[-1]
        err = np.linalg.norm(forces - truth, axis=1) / np.linalg.norm(truth, axis=1)
        summary = {"material": label, "steps": steps, "nodes": body.n_input,
                   "patch_nodes": len(control.nodes), "truth": truth, "forces": forces,
                   "relative_error": err, "setup_s": t_setup,
                   "tracking_s": sum(s.time for s in tracker.steps),
                   "evaluations": [s.evaluations for s in tracker.steps],
                   "converged": [bool(s.converged) for s in tracker.steps]}

        def write() -> None:
            results.write_series_xdmf(tmp / "result.xdmf", body.input_points, tets, fields)
            plots.plot_forces(tmp / "forces.png", forces, truth,
                              title=f"tool force over {steps} frames ({label})")
            plots.plot_registration(
                tmp / "registration.png", body.input_points, last.displacement,
                body.zones["matching"].triangles, boundary_triangles(tets)[0], clouds[-1],
                last.nodal_forces, title=f"last frame: |F| = {np.linalg.norm(last.force):.3f} "
                f"N (true {np.linalg.norm(truth[-1]):.3f} N)")
            results.save_json(tmp / "report.json", summary)

        # (every rank has the answers; the files are rank 0's, and an error writing them
        # reaches every rank, so that none waits for the others under mpirun)
        results.on_root(body.comm, write)
    say(f"{label}: phantom {body.n_input} nodes, patch {len(control.nodes)} nodes, "
        f"{steps} frames tracked in {summary['tracking_s']:.1f} s "
        f"(set-up and synthetic clouds {t_setup:.1f} s)")
    for k in sorted({0, steps // 2, steps - 1}):
        say(f"  frame {k + 1:2d}: |F| estimated {np.linalg.norm(forces[k]):.3f} N, "
            f"true {np.linalg.norm(truth[k]):.3f} N ({err[k]:.0%} error)")
    say(f"  median force error {np.median(err):.1%}; pictures {out}/forces.png, "
        f"{out}/registration.png; ParaView {out}/result.xdmf (Xdmf3 reader, a time series)")
    return summary


# %%
def arguments(description: str, default_out: Path):
    """The demos' command line: an optional output folder and ``--quick``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("out", nargs="?", type=Path, default=default_out,
                   help=f"output folder, replaced if it holds an earlier run "
                        f"(default {default_out})")
    p.add_argument("--quick", action="store_true", help="fewer frames (what the tests run)")
    return p.parse_args()


if __name__ == "__main__":
    args = arguments("Force estimation on the phantom, linear model.", ROOT / "output" / "force")
    run(args.out, lr.LinearElastic(4500.0, 0.45), steps=3 if args.quick else 10)
