"""Cost of the nonlinear solves of a warm-started neo-Hookean force-tracking sequence.

Emulates the tracking of the published neo-Hookean sequence s1 (3829-node
``mesh-remeshed`` liver, E = 4500 Pa, nu = 0.49, nodal control on the 18-node
admissible zone) without a tracking layer: one `Misfit` and one
`ReducedFunctional` per cloud on one shared `ForwardModel` (so the state and the
factorisation carry over), each cloud registered by `minimize` from the previous
control with the paper's rule (projected-gradient inf-norm below 5e-4 times that
at zero control for the first cloud, L-BFGS-B memory = control size, factr 10).
Prints per update: evaluations, Newton iterations, factorisations, GMRES
iterations, ms per evaluation (forward / adjoint), force error against
``true-forces.npy``; then a cold Newton solve from zero on the phantom
(``meshes/phantom.msh``) under a load that moves it by about 1 cm.

``--baseline`` also runs PETSc's SNES as liverreg 0.1 used it
(``nonlinear_solver="snes-direct"``: ``bt`` line search on the residual norm, a
fresh LU per Newton step and for the adjoint), so that one run shows before and
after.

Measured 2026-12-15 (``--steps 3``, host, Debian 12, PETSc 3.18; the machine is
shared, so compare the counts more than the seconds), the Newton of liverreg's
own loop and line search (before) against the same gains on PETSc SNES (after:
``bt`` on the energy as SNES objective, shell tangent, lagged Cholesky):

| cloud | evals | Newton its before / after | factorisations | GMRES its | error % |
|---|---|---|---|---|---|
| 0 | 36 | 182 / 176 | 75 / 64 | 1242 / 1046 | 9.86 / 9.86 |
| 1 | 11 | 109 / 64 | 60 / 24 | 1046 / 392 | 6.93 / 6.93 |
| 2 | 11 | 93 / 85 | 47 / 31 | 787 / 581 | 9.25 / 9.25 |

warm updates: 29.3 s before (the run shared the machine with tests) and 10.8 s
after per update; cold phantom solve: 7 Newton iterations, 3 factorisations,
26 GMRES iterations both, 1.72 s before and 1.22 s after. Where the fewer
iterations after come from is not isolated; the two differ in a GMRES solve
stopped at its limit (now its step is kept and the next step has a fresh
factorisation; before it was redone on a fresh one) and in bt's details.
``--trial-scale S`` also runs the
sequence with L-BFGS-B's first trial step of each warm update made S times the
norm of the previous control instead of 1 N (by scaling the optimiser's
variable; the stopping rule is unchanged in the control): that trial step, five
times the force sought, costs most of an update's Newton iterations otherwise.

``--profile`` profiles the warm updates (cProfile) and prints the functions
that take the most time of their own: where an evaluation's time goes
(factorisations are PC.setUp, back-substitutions are inside SNES.solve and
KSP.solve, tangent actions and residuals are assemble_vector).

Usage: .venv/bin/python benchmarks/newton_cost.py [--data DIR] [--steps N] [--baseline]
       [--trial-scale S] [--refactor-iterations N] [--profile] [--json FILE]
       [--skip-sequence] [--skip-phantom]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

import liverreg as lr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "meshes"))
from phantom import tool_patch  # noqa: E402

E, NU = 4500.0, 0.49

CONFIGS = {
    "newton": {},  # the defaults
    "snes-direct": {"nonlinear_solver": "snes-direct"},
}


def counters(model, rf=None):
    out = {"newton": model.newton_iterations, "factorisations": model.factorisations,
           "krylov": model.krylov_iterations}
    if rf is not None:
        out.update(evaluations=rf.evaluations, forward=rf.timings["forward"],
                   adjoint=rf.timings["adjoint"], misfit=rf.timings["misfit"])
    return out


def sequence(data: Path, steps: int, kwargs: dict, trial_scale: float | None = None,
             profile: bool = False) -> list[dict]:
    mesh = data / "liver" / "mesh-remeshed"
    seq = data / "liver" / "sequences" / "neohookean" / "s1"
    body = lr.load_mesh(mesh / "liver.msh", fixed=mesh / "dirichlet-vertices.npy",
                        loaded=seq / "forces-vertices-remeshed.npy",
                        matching=mesh / "matching-triangles.npy")
    truth = np.load(seq / "true-forces.npy")
    model = lr.ForwardModel(body, lr.NeoHookean(E, NU), **kwargs)
    control = lr.Control(body, "nodal")
    c, gtol_abs, rows = np.zeros(control.size), None, []
    unit_scale = control.scale.copy()
    prof = cProfile.Profile() if profile else None
    for k in range(steps):
        if prof is not None and k == 1:  # the warm updates only
            prof.enable()
        misfit = lr.Misfit(body, seq / "pointclouds" / f"pc{k:02d}.txt")
        rf = lr.ReducedFunctional(model, control, misfit)
        before, t0 = counters(model, rf), time.perf_counter()
        if gtol_abs is None:  # the paper's rule: fixed by the first cloud's gradient at zero
            gtol_abs = 5e-4 * float(np.abs(rf(control.to_optimizer(c))[1]).max())
        s = 1.0
        if trial_scale is not None and k > 0:
            # L-BFGS-B's first trial step is 1 in its variable z: with z = c / s it is
            # s in the control; the gradient rule scales alike (same stop in c)
            s = trial_scale * float(np.linalg.norm(c))
            control.scale = unit_scale / s
        res = lr.minimize(rf, c0=c, gtol_abs=gtol_abs * s, norm="inf", memory=control.size,
                          factr=10)
        control.scale = unit_scale
        wall = time.perf_counter() - t0
        after = counters(model, rf)
        d = {key: after[key] - before[key] for key in after}
        ne = max(d["evaluations"], 1)
        err = float(np.linalg.norm(res.force - truth[k]) / np.linalg.norm(truth[k]))
        rows.append({"cloud": k, "time_s": wall, "evaluations": d["evaluations"],
                     "newton_iterations": d["newton"], "factorisations": d["factorisations"],
                     "krylov_iterations": d["krylov"],
                     "ms_forward_per_evaluation": 1e3 * d["forward"] / ne,
                     "ms_adjoint_per_evaluation": 1e3 * d["adjoint"] / ne,
                     "ms_misfit_per_evaluation": 1e3 * d["misfit"] / ne,
                     "error_percent": 100 * err, "success": bool(res.success),
                     "reason": res.reason})
        c = res.control
        print_row(rows[-1])
    print(f"\nlagged factorisation: {model.ksp.getPC().getFactorSolverType()}, "
          f"refactorisation after {model.refactor_threshold():.1f} extra GMRES iterations")
    if prof is not None:
        prof.disable()
        print("\nprofile of the warm updates (cProfile, by own time):\n")
        pstats.Stats(prof, stream=sys.stdout).sort_stats("tottime").print_stats(12)
    return rows


def print_row(r: dict) -> None:
    print(f"| {r['cloud']:2d} | {r['time_s']:7.2f} | {r['evaluations']:3d} | "
          f"{r['newton_iterations']:4d} | {r['factorisations']:3d} | {r['krylov_iterations']:4d} "
          f"| {r['ms_forward_per_evaluation']:7.1f} | {r['ms_adjoint_per_evaluation']:7.1f} | "
          f"{r['error_percent']:5.2f} | {'yes' if r['success'] else 'NO: ' + r['reason']} |",
          flush=True)


def phantom_cold(kwargs: dict, repeat: int = 3) -> dict:
    """Newton from zero on the phantom, a traction on the demo's patch (~1 cm)."""
    mesh_file = ROOT / "meshes" / "phantom.msh"
    points, _, groups, _ = lr.read_mesh_file(mesh_file)
    patch, _ = tool_patch(points, groups)
    body = lr.load_mesh(mesh_file, fixed="fixed", loaded=patch, matching="matching")
    control = lr.Control(body, "l2")
    load = control.load(control.uniform((0.0, -225.0, -75.0)))
    times = []
    for _ in range(repeat):
        model = lr.ForwardModel(body, lr.NeoHookean(E, NU), **kwargs)
        t0 = time.perf_counter()
        model.solve(load)
        times.append(time.perf_counter() - t0)
    disp = np.linalg.norm(model.u.x.array.reshape(-1, 3), axis=1).max()
    return {"time_s": float(np.median(times)), "newton_iterations": model.newton_iterations,
            "factorisations": model.factorisations, "krylov_iterations": model.krylov_iterations,
            "max_displacement_mm": 1e3 * float(disp),
            "force_N": control.resultant(control.uniform((0.0, -225.0, -75.0))).tolist(),
            "residuals": [float(r) for r in model.residual_history]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get(
        "LIVERREG_DATA", str(ROOT.parent / "shared" / "data" / "mestdagh2022")),
        help="the published data (default $LIVERREG_DATA, else ../shared/data/mestdagh2022)")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--baseline", action="store_true",
                   help="also run liverreg 0.1's SNES settings (slow: about 45 s per update)")
    p.add_argument("--trial-scale", type=float, default=None,
                   help="also run with L-BFGS-B's first trial step of each warm update "
                   "scaled to this fraction of the control's norm (by scaling its variable)")
    p.add_argument("--refactor-iterations", type=int, default=None,
                   help="ForwardModel's refactor_iterations for the new solver (default: its "
                   "own, the rent-or-buy rule on measured costs)")
    p.add_argument("--profile", action="store_true", help="cProfile the warm updates")
    p.add_argument("--json", default=None)
    p.add_argument("--skip-sequence", action="store_true")
    p.add_argument("--skip-phantom", action="store_true")
    args = p.parse_args(argv)
    if args.refactor_iterations is not None:
        CONFIGS["newton"] = {"refactor_iterations": args.refactor_iterations}
    configs = ["newton"] + (["snes-direct"] if args.baseline else [])
    runs = [(name, None) for name in configs]
    if args.trial_scale is not None:
        runs.insert(1, ("newton", args.trial_scale))
    out = {"date": time.strftime("%Y-%m-%d"), "sequence": {}, "phantom": {}}
    print(f"# liverreg Newton cost, neo-Hookean E = {E:g} Pa, nu = {NU}; {out['date']}")
    data = Path(args.data)
    if not args.skip_sequence:
        if not (data / "liver" / "mesh-remeshed").is_dir():
            print(f"\npublished data not found at {data} (give --data DIR): "
                  "sequence skipped")
        else:
            for name, ts in runs:
                label = name if ts is None else f"{name}, first trial step {ts:g} |c|"
                print(f"\n## sequence neohookean/s1, mesh-remeshed, {label}\n")
                print("| cloud | time (s) | evals | Newton its | factorisations | GMRES its | "
                      "forward ms/eval | adjoint ms/eval | error % | converged |")
                print("|---|---|---|---|---|---|---|---|---|---|")
                rows = sequence(data, args.steps, CONFIGS[name], ts, args.profile)
                out["sequence"][label] = rows
                warm = rows[1:] or rows
                ev = sum(r["evaluations"] for r in warm)
                print(f"\nwarm updates (clouds 1-{len(rows) - 1}): "
                      f"{np.mean([r['time_s'] for r in warm]):.3f} s per update, "
                      f"{ev / len(warm):.1f} evaluations, "
                      f"{sum(r['newton_iterations'] for r in warm) / max(ev, 1):.2f} Newton "
                      "iterations per evaluation, "
                      f"{1e3 * sum(r['time_s'] for r in warm) / max(ev, 1):.0f} ms per evaluation")
    if not args.skip_phantom:
        print("\n## cold Newton solve from zero, phantom (3226 nodes), ~1 cm\n")
        print("| solver | time (s) | Newton its | factorisations | GMRES its | max |u| (mm) |")
        print("|---|---|---|---|---|---|")
        for name in configs:
            r = phantom_cold(CONFIGS[name])
            out["phantom"][name] = r
            print(f"| {name} | {r['time_s']:.2f} | {r['newton_iterations']} | "
                  f"{r['factorisations']} | {r['krylov_iterations']} | "
                  f"{r['max_displacement_mm']:.1f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
