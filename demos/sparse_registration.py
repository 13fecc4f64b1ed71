# %% [markdown]
# # Sparse-data registration on the phantom liver
#
# A synthetic intra-operative case, as in the Sparse Data Challenge: contacts push
# on the hidden posterior face of the phantom, a camera sees a third of the
# deformed anterior face, with 1 mm noise and a rigid misalignment of the frames.
# We register the pre-operative model onto that cloud: rigid ICP first, then the
# elastic stage (optimal control of the posterior traction, stopped by the
# discrepancy principle at the noise level estimated from the cloud), and compare
# the target registration error (TRE) on 150 interior targets with rigid-only.
# The case is generated on a finer phantom mesh than the one registered (no
# inverse crime). Run: `.venv/bin/python demos/sparse_registration.py [OUTDIR]
# [--quick]` (under a minute; `--quick` leaves out the cross-validated stop).

# %%
import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path

from mpi4py import MPI

import liverreg as lr
from liverreg.results import on_root
from liverreg.sparse import SparseRegistration
from liverreg.synthetic import generate_sparse_case
from liverreg.targets import TargetInterpolator, tre

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "meshes"))
from phantom import load_phantom  # noqa: E402

cli = argparse.ArgumentParser(description="Sparse-data registration on the phantom.")
cli.add_argument("out", nargs="?", type=Path, default=ROOT / "output",
                 help=f"output folder (default {ROOT / 'output'})")
cli.add_argument("--quick", action="store_true",
                 help="leave out the cross-validated stop (what the tests run)")
args = cli.parse_args()
out = args.out
say = partial(on_root, MPI.COMM_WORLD, print)  # print on rank 0: it runs under mpirun too
material = lr.LinearElastic(E=20e3, nu=0.45)

# %% [markdown]
# The generating mesh (6.5 mm) and the registering one (`meshes/phantom.msh`,
# 7.5 mm). Its groups are the zones: `matching` the anterior face the camera
# sees, `loaded` the posterior face where the contacts act, `fixed` a small patch.

# %%
t0 = time.perf_counter()
gen = load_phantom(0.0065)
body = lr.load_mesh(ROOT / "meshes" / "phantom.msh")
case = generate_sparse_case(gen, material, seed=4, coverage=(0.28, 0.36), noise=0.001,
                            misalign=True, source="phantom 6.5 mm")
say(f"cloud: {len(case.cloud)} points on {case.coverage:.0%} of the anterior face, "
      f"noise 1 mm, peak deformation {case.metadata['peak'] * 1e3:.1f} mm, "
      f"{len(case.targets)} targets")

# %% [markdown]
# Registration. The model is factorised once (`SparseRegistration`); a cloud
# then takes the ICP and a few L-BFGS-B iterations. With `reduced_operator=False`
# each iteration is a forward and an adjoint solve; the default precomputes the
# surface response (seconds, before the operation) and makes iterations cheaper.

# %%
sr = SparseRegistration(body, material, reduced_operator=False)
interp = TargetInterpolator(body, case.targets)
rigid = sr.rigid_only(case.cloud)
elastic = sr.register(case.cloud)  # rigid, then elastic; noise estimated
e_none = tre(case.targets, case.targets_true)
e_rigid = tre(rigid.map(interp), case.targets_true)
e_el = tre(elastic.map(interp), case.targets_true)
say(f"noise estimated from the cloud: {elastic.noise * 1e3:.2f} mm; stop: {elastic.reason}")
for name, e in [("no registration", e_none), ("rigid ICP only", e_rigid),
                ("rigid + elastic", e_el)]:
    say(f"{name:>16}: TRE mean {e.mean * 1e3:5.2f}  median {e.median * 1e3:5.2f}  "
          f"max {e.max * 1e3:5.2f} mm")

# %% [markdown]
# On a partial cloud the ICP of the undeformed surface also takes out the part of
# the deformation that looks like a rigid motion (the organ swinging about its
# fixed patch). `register` therefore does not freeze that pose: the elastic stage
# re-aligns the *deformed* surface at every evaluation (the pose projected out),
# so that pose and load are estimated together; what a rigid motion explains
# stays pose. A noisy cloud that a rigid motion already fits to the noise level is
# left at that (the stop reason says so): with 1 mm of noise on this phantom that
# is most misaligned cases (7 of the 9 seeds 1-8 and 11 with dolfinx 0.5, where
# this one, seed 4, goes on; the draw follows dolfinx's cell order, so 0.9 draws
# other cases from the same seeds). When the frames are known to agree (a
# calibrated, tracked camera) the rigid stage can be skipped (`rigid=False`) and
# the elastic stage explains the whole motion, with the fixed zone where the model
# has it: better than rigid-only on 7 of those 9 seeds (the benchmark,
# `benchmarks/sparse_registration.py`, measures seeded sets of both kinds).

# %%
aligned = generate_sparse_case(gen, material, seed=4, coverage=(0.28, 0.36), noise=0.001)
interp_a = TargetInterpolator(body, aligned.targets)
e_rigid_a = tre(sr.rigid_only(aligned.cloud).map(interp_a), aligned.targets_true)
e_el_a = tre(sr.register(aligned.cloud, rigid=False).map(interp_a), aligned.targets_true)
say(f"aligned frames: rigid ICP only {e_rigid_a.mean * 1e3:.2f} mm, "
      f"elastic alone {e_el_a.mean * 1e3:.2f} mm (mean TRE)")

# %% [markdown]
# Without any noise level: `stop="cv"` runs the elastic stage on the cloud less
# each of 5 compact patches of it and stops the full run at the iteration count
# whose registration best predicts the held-out patches (cross-validation). More
# accurate on the benchmark's sets, about 6 times slower.

# %%
if not args.quick:
    cv = sr.register(aligned.cloud, rigid=False, stop="cv")
    e_cv = tre(cv.map(interp_a), aligned.targets_true)
    say(f"aligned frames, cross-validated stop: {e_cv.mean * 1e3:.2f} mm (mean TRE); "
          f"{cv.reason}")
say(f"total {time.perf_counter() - t0:.1f} s")
summary = {"seed": 4, "noise_estimated_m": elastic.noise, "stop": elastic.reason,
           "tre_mean_m": {"none": e_none.mean, "rigid": e_rigid.mean, "rigid+elastic": e_el.mean,
                          "aligned rigid": e_rigid_a.mean, "aligned elastic": e_el_a.mean}}
if not args.quick:
    summary["tre_mean_m"]["aligned cv"] = e_cv.mean


def write_summary() -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "tre.json").write_text(json.dumps(summary, indent=1))


on_root(body.comm, write_summary)  # (rank 0 writes; its error reaches every rank)

# %% [markdown]
# Pictures (only when matplotlib is importable): each method's distribution of the
# targets' errors, and each target's error against the best baseline's. From the
# command line, `liverreg register ... --targets T --targets-true TT --png` draws
# the same (`tre.png`), with `--springs` for the fictive-spring baseline too.

# %%
try:
    import matplotlib  # noqa: F401
except ImportError:
    matplotlib = None


def pictures() -> list:
    from liverreg import plots

    pics = [plots.plot_target_errors(
        out / "sparse_registration.png",
        {"rigid ICP only": 1e3 * e_rigid.errors, "rigid + elastic": 1e3 * e_el.errors},
        unit="mm", title=f"misaligned cloud, {len(case.targets)} targets")]
    aligned_errors = {"rigid ICP only": 1e3 * e_rigid_a.errors,
                      "elastic, discrepancy stop": 1e3 * e_el_a.errors}
    if not args.quick:
        aligned_errors["elastic, cross-validated stop"] = 1e3 * e_cv.errors
    pics.append(plots.plot_target_errors(out / "sparse_aligned.png", aligned_errors, unit="mm",
                                         title="aligned cloud (a tracked camera)"))
    return pics


if matplotlib is not None:
    say("wrote " + ", ".join(str(p) for p in on_root(body.comm, pictures)))
