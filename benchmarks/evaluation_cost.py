"""Cost of the pieces of a registration on the paper's 3829-node liver.

Prints tables: set-up (assembly, factorisation, one solve), one evaluation of
Phi and its gradient split into forward / misfit / adjoint, and one registration
of cloud pc10 from zero, for the linear model (with and without the precomputed
reduced operator) and the neo-Hookean one.

Usage: .venv/bin/python benchmarks/evaluation_cost.py [--data DIR] [--repeat N] [--skip-neohookean]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

import liverreg as lr

ROOT = Path(__file__).resolve().parents[1]


def setup_costs(body, material):
    from dolfinx.fem import petsc as fem_petsc

    t0 = time.perf_counter()
    model = lr.ForwardModel(body, material)  # compiles forms, assembles, factorises (linear)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    A = fem_petsc.assemble_matrix(model._tangent, bcs=model.bcs)
    A.assemble()
    t_asm = time.perf_counter() - t0
    from petsc4py import PETSc

    ksp = PETSc.KSP().create(body.comm)
    ksp.setOptionsPrefix(model.prefix)
    ksp.setOperators(A)
    ksp.setFromOptions()
    t0 = time.perf_counter()
    ksp.setUp()
    t_fac = time.perf_counter() - t0
    b, x = A.createVecs()
    b.set(1.0)
    t0 = time.perf_counter()
    ksp.solve(b, x)
    t_sol = time.perf_counter() - t0
    return model, {"model set-up (JIT incl.)": t_init, "assembly": t_asm,
                   "factorisation": t_fac, "one solve": t_sol}


def evaluation_split(rf, c, repeat):
    """Mean seconds per evaluation at distinct controls near c, split by stage."""
    rng = np.random.default_rng(0)
    before = dict(rf.timings)
    t0 = time.perf_counter()
    for _ in range(repeat):
        rf.evaluate(c * (1 + 1e-3 * rng.standard_normal(c.size)))
    total = (time.perf_counter() - t0) / repeat
    split = {k: (rf.timings[k] - before[k]) / repeat for k in ("forward", "misfit", "adjoint")}
    return total, split


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get(
        "LIVERREG_DATA", str(ROOT.parent / "shared" / "data" / "mestdagh2022")),
        help="the published data (default $LIVERREG_DATA, else ../shared/data/mestdagh2022)")
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--skip-neohookean", action="store_true")
    args = p.parse_args(argv)
    data = Path(args.data)
    mesh = data / "liver" / "mesh-remeshed"
    if not mesh.is_dir():
        sys.exit(f"published data not found at {data} (give --data DIR)")
    cases = [("linear", lr.LinearElastic(20000.0, 0.45), True),
             ("linear", lr.LinearElastic(20000.0, 0.45), False)]
    if not args.skip_neohookean:
        cases.append(("neohookean", lr.NeoHookean(4500.0, 0.49), False))

    print(f"# liverreg evaluation cost, mesh-remeshed (3829 nodes), cloud pc10 of s1; "
          f"{time.strftime('%Y-%m-%d')}")
    rows_setup, rows_eval, rows_reg = [], [], []
    for name, material, dense in cases:
        seq = data / "liver" / "sequences" / name / "s1"
        body = lr.load_mesh(mesh / "liver.msh", fixed=mesh / "dirichlet-vertices.npy",
                            loaded=seq / "forces-vertices-remeshed.npy",
                            matching=mesh / "matching-triangles.npy")
        model, setup = setup_costs(body, material)
        if dense or name != "linear":
            rows_setup.append((name, setup))
        control = lr.Control(body, "nodal")
        misfit = lr.Misfit(body, seq / "pointclouds" / "pc10.txt")
        t0 = time.perf_counter()
        rf = lr.ReducedFunctional(model, control, misfit, reduced_operator=dense)
        t_rf = time.perf_counter() - t0
        label = f"{name}{' (reduced operator)' if dense else ''}"
        truth = np.load(seq / "true-forces.npy")[10]
        res = lr.minimize(rf, gtol=5e-4)
        err = np.linalg.norm(res.force - truth) / np.linalg.norm(truth)
        total, split = evaluation_split(rf, res.control, args.repeat if name == "linear" else 3)
        rows_eval.append((label, total, split, t_rf))
        rows_reg.append((label, res.time, res.evaluations, res.iterations, err, res.reason))

    print("\n## set-up (s)\n| model | " + " | ".join(rows_setup[0][1]) + " |")
    print("|---" * (len(rows_setup[0][1]) + 1) + "|")
    for name, s in rows_setup:
        print(f"| {name} | " + " | ".join(f"{v:.4f}" for v in s.values()) + " |")
    print("\n## one evaluation of Phi and its gradient (ms)")
    print("| model | total | forward | misfit | adjoint | reduced-functional set-up (s) |")
    print("|---|---|---|---|---|---|")
    for label, total, split, t_rf in rows_eval:
        print(f"| {label} | {1e3 * total:.2f} | {1e3 * split['forward']:.2f} | "
              f"{1e3 * split['misfit']:.2f} | {1e3 * split['adjoint']:.2f} | {t_rf:.3f} |")
    print("\n## registration of pc10 from zero (L-BFGS-B, relative gradient 5e-4)")
    print("| model | time (s) | evaluations | iterations | force error | stopped |")
    print("|---|---|---|---|---|---|")
    for label, t, ne, ni, err, reason in rows_reg:
        print(f"| {label} | {t:.3f} | {ne} | {ni} | {100 * err:.1f} % | {reason} |")


if __name__ == "__main__":
    main()
