"""Sparse-data registration benchmark: rigid ICP only, fictive springs, optimal control.

A fixed seeded set of synthetic cases (`liverreg.synthetic`), 12 per mesh, each
generated on one mesh and registered on another (no inverse crime):

* phantom: generated on a refined phantom (``meshes/phantom.py``, size 6 mm,
  about 5 600 nodes), registered on ``meshes/phantom.msh`` (7.5 mm, 3 226 nodes);
  zones: the mesh's groups (matching = anterior, loaded = posterior, fixed);
* liver (the paper's, when the published data is present): generated on
  mesh-default, registered on mesh-remeshed; fixed = dirichlet-vertices.npy,
  and the anterior (seen) / posterior (loaded) faces split by the outward
  normal relative to the view axis of `liverreg.sparse.view_zones` (the
  liver's thinnest principal axis, oriented away from the fixed zone).

Cases: 4 per coverage band (20-28 %, 28-36 %, 36-44 % of the anterior surface),
noise 0 or 1 mm alternately, peak deformation 5-15 mm, linear model (E 20 kPa,
nu 0.45). The optimal control is told nothing about the noise: its level is
estimated from each cloud. By default the clouds are in the model's frame
(aligned, as after a tracked-camera calibration) and the elastic methods start
there; ``--misaligned`` adds a random rigid misalignment (up to 10 degrees and
2 cm) and every method starts with the ICP.

The spring stiffness is tuned once per mesh on a separate seed (two cases, a
log grid; the best mean TRE wins) before the set is run.

Usage::

    .venv/bin/python benchmarks/sparse_registration.py [--json FILE] [--misaligned]
        [--meshes phantom liver] [--data DIR] [--dev | --seed-offset N]

``--dev`` runs the development set (the same recipe, seeds offset by 100): every
choice of a default is made there; the seeded set is only run to report it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "meshes"))

import liverreg as lr  # noqa: E402
from liverreg import sparse  # noqa: E402
from liverreg.sparse import SparseRegistration, view_zones  # noqa: E402
from liverreg.synthetic import COVERAGE_BANDS, generate_sparse_case  # noqa: E402
from liverreg.targets import TargetInterpolator, tre  # noqa: E402

MATERIAL = lr.LinearElastic(20e3, 0.45)
CASES = 12
TUNING_SEEDS = (9001, 9002)
METHODS = ("rigid", "springs", "optimal-control")
MESHES = ("phantom", "liver")


def phantom_bodies():
    from phantom import load_phantom

    gen = load_phantom(0.006)
    reg = lr.load_mesh(ROOT / "meshes" / "phantom.msh")
    return gen, reg


def liver_body(folder: Path) -> lr.Body:
    points, tets, _, _ = lr.read_mesh_file(folder / "liver.msh")
    fixed = np.load(folder / "dirichlet-vertices.npy")
    seen, hidden, _ = view_zones(points, tets, fixed)
    return lr.create_body(points, tets, fixed=fixed, loaded=hidden, matching=seen)


def liver_bodies(data: Path):
    base = data / "liver"
    return liver_body(base / "mesh-default"), liver_body(base / "mesh-remeshed")


#: --dev: the development set, the same recipe with other seeds (1100-1111 phantom,
#: 2100-2111 liver). Choices are made on it; the seeded set only reports them.
DEV_OFFSET = 100


def case_spec(mesh_index: int, i: int, seed_offset: int = 0) -> dict:
    return {"seed": 1000 * (mesh_index + 1) + i + seed_offset,
            "coverage": COVERAGE_BANDS[i % 3],
            "noise": 0.001 if (i // 3) % 2 else 0.0}


#: the benchmark's --stop choices, as `SparseRegistration.register` options
STOP_OPTIONS = {"plain": {}, "white": {"whiteness": True}, "cv": {"stop": "cv"}}


def run_methods(sr, case, interp, stiffness, misaligned, methods=METHODS, stop="plain"):
    rigid = True if misaligned else False
    out = {}
    r = sr.rigid_only(case.cloud)
    out["rigid"] = (r, tre(r.map(interp), case.targets_true))
    if stiffness is not None and "springs" in methods:
        r = sr.spring_baseline(case.cloud, stiffness, rigid=rigid,
                               max_iterations=sparse.SPRING_UPDATES, tol=sparse.SPRING_TOL)
        out["springs"] = (r, tre(r.map(interp), case.targets_true))
    r = sr.register(case.cloud, rigid=rigid, **STOP_OPTIONS[stop])  # noise never given
    out["optimal-control"] = (r, tre(r.map(interp), case.targets_true))
    return out


def tune_springs(gen, gm, sr, misaligned) -> tuple[float, dict]:
    cases = [generate_sparse_case(gen, MATERIAL, s, coverage=COVERAGE_BANDS[k % 3],
                                  noise=0.001 * (k % 2), misalign=misaligned, model=gm)
             for k, s in enumerate(TUNING_SEEDS)]
    return sr.tune_springs(cases, rigid=misaligned, grid=sparse.SPRING_GRID)


def summarise(rows, method) -> dict:
    e = np.concatenate([r[method]["errors"] for r in rows]) if rows else np.zeros(0)
    means = np.array([r[method]["mean"] for r in rows])
    return {"mean": float(e.mean()), "std": float(e.std()), "median": float(np.median(e)),
            "case_mean_max": float(means.max()), "time": float(np.mean(
                [r[method]["time"] for r in rows]))}


def run_mesh(name, index, gen, reg, misaligned, log, methods=METHODS, seed_offset=0,
             inner_product=None, stop="plain"):
    t = time.perf_counter()
    gm = lr.ForwardModel(gen, MATERIAL)
    sr = SparseRegistration(reg, MATERIAL, **({"inner_product": inner_product}
                                              if inner_product else {}))
    setup = time.perf_counter() - t
    log(f"[{name}] generating {gen.n_input} nodes, registering {reg.n_input} nodes, "
        f"{sr.control.size} control dofs, set-up {setup:.1f} s")
    stiffness, scores = (tune_springs(gen, gm, sr, misaligned) if "springs" in methods
                         else (None, {}))
    if stiffness is not None:
        log(f"[{name}] spring stiffness {stiffness:g} N/m per point (tuned on seeds "
        f"{TUNING_SEEDS}: " + ", ".join(f"{k:g}: {v * 1e3:.2f} mm" for k, v in scores.items())
        + ")")
    rows = []
    for i in range(CASES):
        spec = case_spec(index, i, seed_offset)
        case = generate_sparse_case(gen, MATERIAL, spec["seed"], coverage=spec["coverage"],
                                    noise=spec["noise"], misalign=misaligned, model=gm,
                                    source=name)
        interp = TargetInterpolator(reg, case.targets)
        res = run_methods(sr, case, interp, stiffness, misaligned, methods, stop)
        row = {"seed": spec["seed"], "band": list(spec["coverage"]), "coverage": case.coverage,
               "noise": spec["noise"], "points": len(case.cloud),
               "peak": case.metadata["peak"],
               "no_registration": tre(case.targets, case.targets_true).mean,
               "outside_targets": int(interp.outside.sum())}
        for m, (r, e) in res.items():
            row[m] = {"mean": e.mean, "median": e.median, "max": e.max,
                      "errors": e.errors.tolist(), "time": r.time, "iterations": r.iterations,
                      "reason": r.reason, "rms": r.rms}
            if m == "optimal-control":
                row[m]["noise_estimate"] = r.noise
                # where a case's time goes (rigid stage, noise estimate, folds, elastic)
                row[m]["timings"] = dict(r.timings)
        rows.append(row)
        oc = row["optimal-control"]
        est = ("" if oc["noise_estimate"] is None  # (a cross-validated stop estimates none)
               else f" (est. {oc['noise_estimate'] * 1e3:.2f})")
        log(f"[{name}] seed {spec['seed']} cover {case.coverage:.2f} noise "
            f"{spec['noise'] * 1e3:.0f} mm{est}: TRE "
            + "  ".join(f"{m} {row[m]['mean'] * 1e3:.2f}" for m in METHODS if m in row)
            + f" mm; OC {oc['time']:.2f} s, {oc['iterations']} it")
    groups = {}
    for band in COVERAGE_BANDS:
        sel = [r for r in rows if tuple(r["band"]) == band]
        groups[f"{band[0]:.2f}-{band[1]:.2f}"] = {m: summarise(sel, m) for m in methods}
    groups["overall"] = {m: summarise(rows, m) for m in methods}
    return {"mesh": name, "generating_nodes": gen.n_input, "registering_nodes": reg.n_input,
            "control_dofs": sr.control.size, "inner_product": sr.control.inner_product,
            "control_length": sr.control_length, "setup_time": sr.setup_time,
            "spring_stiffness": stiffness, "spring_tuning": {str(k): v for k, v in scores.items()},
            "groups": groups, "cases": rows}


def print_table(result, log):
    log(f"\n{result['mesh']}: TRE in mm (mean / std / median), time per case in s")
    methods = [m for m in METHODS if m in result["groups"]["overall"]]
    log(f"{'coverage':>10} | " + " | ".join(f"{m:^27}" for m in methods))
    for g, stats in result["groups"].items():
        cells = [f"{s['mean'] * 1e3:5.2f} {s['std'] * 1e3:5.2f} {s['median'] * 1e3:5.2f}"
                 f" {s['time']:6.2f}s" for s in (stats[m] for m in methods)]
        log(f"{g:>10} | " + " | ".join(f"{c:^27}" for c in cells))


def check_targets(result) -> dict:
    """The issue's targets, measured."""
    g = result["groups"]
    over = g["overall"]
    bands = [k for k in g if k != "overall"]
    worse = [r["seed"] for r in result["cases"]
             if r["optimal-control"]["mean"] > r["rigid"]["mean"]]
    return {
        "overall_oc_over_rigid": over["optimal-control"]["mean"] / over["rigid"]["mean"],
        "band_oc_over_rigid": {b: g[b]["optimal-control"]["mean"] / g[b]["rigid"]["mean"]
                               for b in bands},
        "band_oc_over_springs": {b: g[b]["optimal-control"]["mean"] / g[b]["springs"]["mean"]
                                 for b in bands if "springs" in g[b]},
        "cases_worse_than_rigid": worse,
        "oc_time_per_case_max": max(r["optimal-control"]["time"] for r in result["cases"]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--misaligned", action="store_true",
                    help="misalign the clouds; every method starts with the ICP")
    ap.add_argument("--meshes", nargs="+", default=list(MESHES), choices=MESHES)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS,
                    help="the methods to run (rigid and optimal-control always are)")
    ap.add_argument("--dev", action="store_true",
                    help=f"the development set: seeds offset by {DEV_OFFSET} (choices are "
                    "made on it, never on the seeded set)")
    ap.add_argument("--seed-offset", type=int, default=None,
                    help="offset the seeds by this (another set made the same way)")
    ap.add_argument("--inner-product", choices=["l2", "h1", "nodal"], default=None,
                    help="the optimal control's inner product (default: the package's)")
    ap.add_argument("--stop", choices=sorted(STOP_OPTIONS), default="plain",
                    help="the optimal control's stop: the plain discrepancy principle (the "
                    "default: the band's upper edge), white residuals in the noise band, "
                    "or cross-validation over spatial folds (cv)")
    ap.add_argument("--data", default=os.environ.get(
        "LIVERREG_DATA", str(ROOT.parent / "shared" / "data" / "mestdagh2022")))
    args = ap.parse_args(argv)
    offset = args.seed_offset if args.seed_offset is not None else (
        DEV_OFFSET if args.dev else 0)
    seeded = {case_spec(k, i)["seed"] for k in range(2) for i in range(CASES)}
    drawn = {case_spec(k, i, offset)["seed"] for k in range(2) for i in range(CASES)}
    if offset and drawn & (seeded | set(TUNING_SEEDS)):
        ap.error(f"--seed-offset {offset} draws seeds of the seeded set or of the spring "
                 "tuning; choose another")
    if min(drawn) < 0:
        ap.error("--seed-offset gives negative seeds")
    out = {"misaligned": args.misaligned, "cases_per_mesh": CASES, "seed_offset": offset,
           "stop": args.stop,
           "meshes": []}

    def log(s):
        print(s, flush=True)

    for name in args.meshes:
        index = MESHES.index(name)  # the mesh's own seeds, whichever meshes are run
        if name == "phantom":
            gen, reg = phantom_bodies()
        else:
            data = Path(args.data)
            if not (data / "liver").is_dir():
                log(f"[liver] published data not found at {data}: skipped")
                continue
            gen, reg = liver_bodies(data)
        methods = tuple(m for m in METHODS
                        if m in args.methods or m in ("rigid", "optimal-control"))
        result = run_mesh(name, index, gen, reg, args.misaligned, log, methods, offset,
                          args.inner_product, args.stop)
        result["targets"] = check_targets(result)
        print_table(result, log)
        log("targets: " + json.dumps(result["targets"], default=float))
        out["meshes"].append(result)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
