"""Robustness of liverreg: bad inputs, solver stress, and interrupted sequences.

Four parts, each a table (and JSON with --json FILE):

1. every bad input of issue 9 given to ``liverreg register`` (in-process): the
   exit code, the one line on stderr, and whether anything was written; and the
   inputs that must run but warn (duplicated points, nu = 0, PETSc options that
   do not exist, a loaded zone partly clamped), with the warnings of report.json;
2. a stress run: a neo-Hookean box under a force growing by factors of 1.5 until
   the forward solve fails, with the Newton iterations each needed and the
   largest force handled (load stepping included);
3. solver faults: L-BFGS-B with over-long first trials where Newton fails, a
   failed trial stopping the run (the old rule) or reported as a bad point so that
   the line search backtracks (the rule now);
4. a ``liverreg track`` of 200 steps on a small box, killed (SIGKILL) at random
   moments and resumed with ``--resume`` until done: steps lost, and the largest
   difference from an uninterrupted run.

Usage: .venv/bin/python benchmarks/robustness.py [--json FILE] [--skip-bad] [--skip-stress]
       [--skip-faults] [--skip-track]
       [--kills N] [--steps N]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "meshes"))

BOX = (0.1, 0.05, 0.05)
EPS = 1e-7
LOADED = f"box:0.06,0.01,{BOX[2] - EPS},0.09,0.04,{BOX[2] + EPS}"
#: the patch on a coarse box (h = 0.025): the far half of the top face
LOADED_COARSE = f"box:0.05,-1,{BOX[2] - EPS},1,1,{BOX[2] + EPS}"


def _patch(spec: str):
    import liverreg as lr

    v = [float(x) for x in spec.split(":")[1].split(",")]
    return lr.Box(tuple(v[:3]), tuple(v[3:]))


# -- the case: a box, a cloud, and a folder of bad files ---------------------------------
def make_case(d: Path, h: float = 0.0125, loaded: str = LOADED) -> dict:
    """A box mesh, a good cloud on its deformed top face, and bad variants of each file."""
    import meshio
    from box import build_box

    import liverreg as lr

    d.mkdir(parents=True, exist_ok=True)
    mesh = d / "box.msh"
    if not mesh.exists():
        build_box(*BOX, h, output=str(mesh))
    body = lr.load_mesh(mesh, fixed="left", loaded=_patch(loaded), matching="top")
    model = lr.ForwardModel(body, lr.LinearElastic(5000.0, 0.45))
    control = lr.Control(body, "l2")
    model.solve(control.load(control.uniform((0.0, 100.0, 200.0))))
    u = body.to_input_order(model.u.x.array.reshape(-1, 3))
    tris = body.zones["matching"].triangles
    w = np.random.default_rng(0).dirichlet(np.ones(3), size=len(tris))
    cloud = np.einsum("ij,ijk->ik", w, (body.input_points + u)[tris])
    points, tets, groups, _ = lr.read_mesh_file(mesh)
    n = len(points)

    np.savetxt(d / "cloud.txt", cloud)
    (d / "empty.txt").write_text("# x y z\n")
    np.savetxt(d / "one.txt", cloud[:1])
    bad = cloud.copy()
    bad[3, 1] = np.nan
    np.savetxt(d / "nan.txt", bad)
    bad[3, 1] = np.inf
    np.savetxt(d / "inf.txt", bad)
    np.savetxt(d / "four-columns.txt", np.column_stack([cloud, cloud[:, 0]]))
    np.savetxt(d / "duplicated.txt", np.concatenate([cloud, cloud[:5]]))
    np.savetxt(d / "far.txt", cloud + [1.0, 0.0, 0.0])
    np.savetxt(d / "millimetres.txt", 1e3 * cloud)

    (d / "garbage.msh").write_text("this is not a mesh\n")
    tri = groups["top"]
    meshio.write(d / "no-tets.vtu", meshio.Mesh(points, [("triangle", tri)]))
    flipped = tets.copy()
    flipped[: len(tets) // 3, [0, 1]] = flipped[: len(tets) // 3, [1, 0]]
    meshio.write(d / "inverted.vtu", meshio.Mesh(points, [("tetra", flipped)]))
    flat = np.vstack([points, points[tets[0, :3]].mean(axis=0)])
    meshio.write(d / "zero-volume.vtu", meshio.Mesh(
        flat, [("tetra", np.vstack([tets, [[*tets[0, :3][[0, 1]], tets[0, 2], n]]]))]))
    two = np.vstack([points, points + [0.3, 0.0, 0.0]])
    meshio.write(d / "disconnected.vtu", meshio.Mesh(two, [("tetra", np.vstack([tets,
                                                                                tets + n]))]))

    left = np.unique(groups["left"])
    np.savetxt(d / "zone-out-of-range.txt", np.append(left, n + 5), fmt="%d")
    np.savetxt(d / "zone-negative.txt", np.append(left, -1), fmt="%d")
    np.savetxt(d / "zone-non-integer.txt", np.append(left[:-1], 1.5))
    np.savetxt(d / "zone-one-node.txt", left[:1], fmt="%d")
    np.savetxt(d / "zone-left.txt", left, fmt="%d")

    (d / "scene-unknown.toml").write_text(
        f'mesh = "box.msh"\ncloud = "cloud.txt"\nfixed = "left"\nloaded = "{LOADED}"\n'
        'matching = "top"\nyoung = 5000\nyoungs_modulus = 5000\n')
    return {"dir": d, "mesh": mesh, "n": n, "points": points, "cloud": cloud}


def base_args(case: dict, out: Path, **over) -> list[str]:
    """``liverreg register`` on the good case; ``over`` replaces options (None drops one)."""
    d = case["dir"]
    opts = {"--mesh": case["mesh"], "--fixed": "left", "--loaded": LOADED, "--matching": "top",
            "--cloud": d / "cloud.txt", "--young": 5000, "--max-iter": 5, "--out": out,
            "--quiet": None}
    for k, v in over.items():
        k = "--" + k.replace("_", "-")
        if v is None:
            opts.pop(k, None)
        else:
            opts[k] = v
    args = ["register"]
    for k, v in opts.items():
        args += [k] if v is None and k == "--quiet" else [k, str(v)]
    return args


def bad_input_cases(case: dict) -> list[dict]:
    """Every bad input tried: what, the arguments' changes, and words the error must have.

    ``kind`` is "error" (non-zero exit, one line naming the file, nothing written)
    or "warning" (exit 0, the words in report.json's warnings).
    """
    d = case["dir"]
    E = "error"
    W = "warning"
    return [
        # point clouds
        dict(group="cloud", what="empty file", kind=E, over={"cloud": d / "empty.txt"},
             words=["empty.txt", "empty"]),
        dict(group="cloud", what="one point", kind=E, over={"cloud": d / "one.txt"},
             words=["one.txt", "at least 3"]),
        dict(group="cloud", what="NaN coordinates", kind=E, over={"cloud": d / "nan.txt"},
             words=["nan.txt", "non-finite"]),
        dict(group="cloud", what="inf coordinates", kind=E, over={"cloud": d / "inf.txt"},
             words=["inf.txt", "non-finite"]),
        dict(group="cloud", what="four columns", kind=E, over={"cloud": d / "four-columns.txt"},
             words=["four-columns.txt", "columns"]),
        dict(group="cloud", what="missing file", kind=E, over={"cloud": d / "nosuch.txt"},
             words=["nosuch.txt", "not found"]),
        dict(group="cloud", what="1 m away from the mesh", kind=E, over={"cloud": d / "far.txt"},
             words=["far.txt", "far from"]),
        dict(group="cloud", what="millimetres against metres", kind=E,
             over={"cloud": d / "millimetres.txt"}, words=["millimetres.txt", "millimetres"]),
        dict(group="cloud", what="duplicated points (tolerated)", kind=W,
             over={"cloud": d / "duplicated.txt"}, words=["duplicated"]),
        # meshes and zones
        dict(group="mesh", what="unreadable file", kind=E, over={"mesh": d / "garbage.msh"},
             words=["garbage.msh", "cannot read"]),
        dict(group="mesh", what="missing file", kind=E, over={"mesh": d / "nosuch.msh"},
             words=["nosuch.msh", "not found"]),
        dict(group="mesh", what="no tetrahedra", kind=E, over={"mesh": d / "no-tets.vtu"},
             words=["no-tets.vtu", "tetrahedra"]),
        dict(group="mesh", what="inverted cells", kind=E, over={"mesh": d / "inverted.vtu",
                                                                "matching": LOADED},
             words=["inverted.vtu", "inverted"]),
        dict(group="mesh", what="zero-volume cell", kind=E, over={"mesh": d / "zero-volume.vtu",
                                                                  "matching": LOADED},
             words=["zero-volume.vtu", "zero volume"]),
        dict(group="mesh", what="disconnected pieces", kind=E,
             over={"mesh": d / "disconnected.vtu", "matching": LOADED},
             words=["disconnected.vtu", "disconnected"]),
        dict(group="zone", what="zone file: index out of range", kind=E,
             over={"fixed": d / "zone-out-of-range.txt"},
             words=["zone-out-of-range.txt", "[0, "]),
        dict(group="zone", what="zone file: negative index", kind=E,
             over={"fixed": d / "zone-negative.txt"}, words=["zone-negative.txt", "[0, "]),
        dict(group="zone", what="zone file: non-integer index", kind=E,
             over={"fixed": d / "zone-non-integer.txt"},
             words=["zone-non-integer.txt", "integers"]),
        dict(group="zone", what="zone selecting no facet (selector)", kind=E,
             over={"loaded": "box:1,1,1,2,2,2"}, words=["--loaded", "box:1,1,1,2,2,2",
                                                        "no boundary"]),
        dict(group="zone", what="zone selecting no facet (one node)", kind=E,
             over={"matching": d / "zone-one-node.txt"},
             words=["zone-one-node.txt", "no boundary"]),
        dict(group="zone", what="no fixed zone (pure traction)", kind=E, over={"fixed": None},
             words=["box.msh", "fixed"]),
        dict(group="zone", what="unknown group name", kind=E, over={"fixed": "lft"},
             words=["lft", "physical group"]),
        dict(group="zone", what="loaded zone inside the fixed zone", kind=E,
             over={"loaded": d / "zone-left.txt"}, words=["zone-left.txt", "fixed zone"]),
        dict(group="zone", what="loaded zone partly inside the fixed zone", kind=W,
             over={"loaded": "box:-1,-1,-1,0.03,1,1"}, words=["fixed zone"]),  # its left face
        # material and options
        dict(group="material", what="nu = 0.5", kind=E, over={"poisson": 0.5},
             words=["--poisson", "[0, 0.5)"]),
        dict(group="material", what="nu = -0.1", kind=E, over={"poisson": -0.1},
             words=["--poisson", "[0, 0.5)"]),
        dict(group="material", what="nu = 0 (valid)", kind=W, over={"poisson": 0.0}, words=[]),
        dict(group="material", what="nu = 0.4999 (P1 locking)", kind=W,
             over={"poisson": 0.4999}, words=["lock"]),
        dict(group="material", what="E = 0", kind=E, over={"young": 0}, words=["--young",
                                                                             "positive"]),
        dict(group="material", what="E = -5000", kind=E, over={"young": -5000},
             words=["--young", "positive"]),
        dict(group="options", what="unknown option name", kind=E, over={"youngs": 5000},
             words=["--youngs"]),
        dict(group="options", what="scene file with an unknown key", kind=E,
             over={"scene": d / "scene-unknown.toml", "mesh": None, "cloud": None,
                   "fixed": None, "loaded": None, "matching": None, "young": None},
             words=["scene-unknown.toml", "youngs_modulus"]),
        dict(group="options", what="PETSc option that does not exist", kind=W,
             over={"petsc_options": "-no_such_option 3"}, words=["no_such_option"]),
        dict(group="options", what="PETSc option with a bad value", kind=E,
             over={"petsc_options": "-pc_type nosuchpc"}, words=["--petsc-options",
                                                                 "nosuchpc"]),
    ]


def run_cli(args: list[str]) -> tuple[int, str, str]:
    """liverreg's main in this process: exit code, stdout, stderr."""
    from liverreg import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def try_bad_input(case: dict, c: dict, out: Path) -> dict:
    """Run one case; what happened (exit, stderr, written, warnings, words found)."""
    args = base_args(case, out, **c["over"])
    code, _, err = run_cli(args)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    written = out.exists() or any(".partial-" in p.name for p in out.parent.iterdir())
    row = {"group": c["group"], "what": c["what"], "kind": c["kind"], "exit": code,
           "stderr": lines, "written": written, "warnings": []}
    if c["kind"] == "error":
        text = lines[-1] if lines else ""
        row["ok"] = (code != 0 and len(lines) == 1 and not written
                     and all(w in text for w in c["words"]))
    else:
        rep = json.loads((out / "report.json").read_text()) if code == 0 else {}
        row["warnings"] = rep.get("warnings", [])
        text = " ".join(row["warnings"])
        row["ok"] = code == 0 and all(w in text for w in c["words"])
    return row


def bad_inputs(work: Path) -> list[dict]:
    case = make_case(work / "case")
    rows = []
    for k, c in enumerate(bad_input_cases(case)):
        rows.append(try_bad_input(case, c, work / f"out{k}"))
    return rows


# -- stress: a neo-Hookean box under growing forces ----------------------------------------
def stress(work: Path, factor: float = 1.5, start: float = 200.0, max_steps: int = 30) -> dict:
    """Raise a uniform traction on the box's loaded patch until Newton gives up."""
    import logging

    import liverreg as lr
    from liverreg.checks import deformation_warnings
    from liverreg.forward import NEWTON

    logging.getLogger("liverreg").setLevel(logging.ERROR)  # the table says it
    case = make_case(work / "case")
    body = lr.load_mesh(case["mesh"], fixed="left", loaded=_patch(LOADED), matching="top")
    control = lr.Control(body, "l2")
    rows, best, plausible = [], None, None
    value = start
    for _ in range(max_steps):
        model = lr.ForwardModel(body, lr.NeoHookean(5000.0, 0.45))  # from rest each time
        c = control.uniform((0.0, 0.0, value))
        t0 = time.perf_counter()
        try:
            model.solve(control.load(c))
            ok, err = True, None
        except lr.ConvergenceError as e:
            ok, err = False, str(e)
        u = body.to_input_order(model.u.x.array.reshape(-1, 3))
        warnings = (deformation_warnings(body.input_points, body.input_cells, u, linear=False)
                    if ok else [])
        inverted = _inverted(body.input_points, body.input_cells, u) if ok else None
        row = {"traction_pa": value, "force_n": float(np.linalg.norm(control.resultant(c))),
               "converged": ok, "newton_iterations": model.newton_iterations,
               # one Newton solve may take snes_max_it = 30 iterations: more is load stepping
               "load_stepping": model.newton_iterations > NEWTON["snes_max_it"],
               "max_displacement_m": float(np.max(np.linalg.norm(u, axis=1))) if ok else None,
               "inverted_tets": inverted, "warnings": warnings,
               "time_s": time.perf_counter() - t0, "error": err}
        rows.append(row)
        if not ok:
            break
        best = row
        if not warnings:
            plausible = row
        value *= factor
    return {"rows": rows, "largest": best, "largest_plausible": plausible}


def _inverted(points, tets, u) -> int:
    X = points[tets]
    dX = (X[:, 1:] - X[:, :1]).transpose(0, 2, 1)
    du = (u[tets][:, 1:] - u[tets][:, :1]).transpose(0, 2, 1)
    return int(np.count_nonzero(np.linalg.det(np.eye(3) + du @ np.linalg.inv(dX)) <= 0))


# -- solver faults: Newton failing at trial points of L-BFGS-B ---------------------------
def faults(work: Path) -> list[dict]:
    """L-BFGS-B from zero with over-long first trials, Newton with or without load steps,
    a failed trial stopping the run (the old rule) or backtracked from (now)."""
    import logging

    import liverreg as lr
    from liverreg import optimize

    logging.getLogger("liverreg").setLevel(logging.ERROR)
    case = make_case(work / "case")
    body = lr.load_mesh(case["mesh"], fixed="left", loaded=_patch(LOADED), matching="top")
    control = lr.Control(body, "l2")
    truth = control.uniform((0.0, 150.0, 400.0))
    gen = lr.ForwardModel(body, lr.NeoHookean(5000.0, 0.45))
    gen.solve(control.load(truth))
    u = body.to_input_order(gen.u.x.array.reshape(-1, 3))
    tris = body.zones["matching"].triangles
    w = np.random.default_rng(0).dirichlet(np.ones(3), size=len(tris))
    cloud = np.einsum("ij,ijk->ik", w, (body.input_points + u)[tris])
    f_true = control.resultant(truth)
    rows = []
    saved = optimize.BACKTRACK_ON_FAILURE
    try:
        for big in (10, 30, 100):
            for steps in (1, 64):
                for backtrack in (False, True):
                    optimize.BACKTRACK_ON_FAILURE = backtrack
                    model = lr.ForwardModel(body, lr.NeoHookean(5000.0, 0.45),
                                            max_load_steps=steps)
                    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud),
                                              reduced_operator=False)
                    first = big * np.linalg.norm(control.to_optimizer(truth))
                    t0 = time.perf_counter()
                    res = lr.minimize(rf, gtol=1e-6, maxiter=100, first_step=first)
                    fails = next((w for w in res.warnings if "trial point" in w), "")
                    rows.append({
                        "first_trial": big, "max_load_steps": steps, "backtrack": backtrack,
                        "success": bool(res.success), "iterations": res.iterations,
                        "force_error": float(np.linalg.norm(res.force - f_true)
                                             / np.linalg.norm(f_true)),
                        "failed_trials": int(fails.split(" at ")[1].split()[0]) if fails
                        else 0, "time_s": time.perf_counter() - t0, "reason": res.reason})
    finally:
        optimize.BACKTRACK_ON_FAILURE = saved
    return rows


# -- a 200-step track, killed and resumed --------------------------------------------------
def _liverreg_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("liverreg")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "liverreg.cli"]


def make_sequence(work: Path, steps: int, per_triangle: int = 1, matching: str = "top",
                  loaded: str = LOADED_COARSE) -> tuple[dict, list[Path]]:
    """A box pulled by a traction rising then falling, one cloud per step."""
    import liverreg as lr

    case = make_case(work / "case", h=0.025, loaded=LOADED_COARSE)
    d = case["dir"]
    body = lr.load_mesh(case["mesh"], fixed="left", loaded=_patch(loaded),
                        matching=matching if matching == "top" else _patch(matching))
    model = lr.ForwardModel(body, lr.LinearElastic(5000.0, 0.45))
    control = lr.Control(body, "l2")
    tris = body.zones["matching"].triangles
    rng = np.random.default_rng(1)
    paths = []
    for k in range(steps):
        s = np.sin(np.pi * (k + 1) / (steps + 1))
        model.solve(control.load(control.uniform((0.0, 50.0 * s, 150.0 * s))))
        u = body.to_input_order(model.u.x.array.reshape(-1, 3))
        w = rng.dirichlet(np.ones(3), size=(per_triangle, len(tris)))
        p = d / f"seq{k:03d}.npy"
        x = (body.input_points + u)[tris]
        np.save(p, np.concatenate([np.einsum("ij,ijk->ik", wi, x) for wi in w]))
        paths.append(p)
    return case, paths


def track_args(case, clouds, out, matching: str = "top",
               loaded: str = LOADED_COARSE) -> list[str]:
    return ["track", "--mesh", str(case["mesh"]), "--fixed", "left", "--loaded", loaded,
            "--matching", matching, "--young", "5000", "--out", str(out), "--quiet",
            "--clouds", *map(str, clouds)]


def killed_track(work: Path, steps: int = 200, kills: int = 5, seed: int = 0) -> dict:
    """Run track uninterrupted, then killed at random moments and resumed: steps lost."""
    from liverreg import results

    case, clouds = make_sequence(work, steps)
    t0 = time.perf_counter()
    ref = work / "reference"
    proc = subprocess.run(_liverreg_cmd() + track_args(case, clouds, ref), capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr)
    t_ref = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    out = work / "killed"
    events, lost, attempts = [], 0, 0
    args = track_args(case, clouds, out)
    per_step = t_ref / steps
    while True:
        attempts += 1
        resume = attempts > 1
        cmd = _liverreg_cmd() + args + (["--resume"] if resume else [])
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if len(events) < kills:
            # kill after a random number of new steps, at a random moment within a step
            start = _completed_steps(out)[1]
            target = start + int(rng.integers(1, max(2, 2 * steps // (kills + 1))))
            while p.poll() is None and _completed_steps(out)[0] < target:
                time.sleep(0.005)
            time.sleep(float(rng.uniform(0.0, per_step)))
            if p.poll() is None:
                before = _completed_steps(out)[0]
                p.send_signal(signal.SIGKILL)
                p.wait()
                after = _completed_steps(out)[1]
                events.append({"rows_before_kill": before, "steps_on_disk": after})
                lost += max(0, before - after)
                continue
        p.wait()
        if p.returncode != 0:
            raise RuntimeError(f"track {'--resume ' if resume else ''}failed: "
                               + p.stderr.read()[-2000:])
        break
    a = results.read_forces_csv(ref / "forces.csv")
    b = results.read_forces_csv(out / "forces.csv")
    fa = np.column_stack([a["fx"], a["fy"], a["fz"]])
    fb = np.column_stack([b["fx"], b["fy"], b["fz"]])
    da, db = np.load(ref / "displacement.npy"), np.load(out / "displacement.npy")
    same_rows = len(fa) == len(fb) == steps
    rel_f = float(np.max(np.abs(fa - fb)) / np.max(np.abs(fa))) if same_rows else None
    rel_u = float(np.max(np.abs(da - db)) / np.max(np.abs(da))) if da.shape == db.shape else None
    return {"steps": steps, "uninterrupted_s": t_ref, "kills": events, "runs": attempts,
            "steps_lost": lost, "rows": len(fb), "force_rel_diff": rel_f,
            "displacement_rel_diff": rel_u}


def _completed_steps(out: Path) -> tuple[int, int]:
    """Rows of forces.csv, and step files, in the partial folders of ``out``."""
    from liverreg.results import CHECKPOINT

    rows = files = 0
    for p in out.parent.glob(f".{out.name}.partial-*"):
        f = p / "forces.csv"
        with contextlib.suppress(OSError):
            rows = max(rows, len(f.read_text().strip().splitlines()) - 1)
        files = max(files, len(list((p / CHECKPOINT).glob("step-*.npz"))))
    return rows, files


# -- tables --------------------------------------------------------------------------------
def print_tables(res: dict) -> None:
    if "bad_inputs" in res:
        print("## bad inputs (liverreg register)")
        print("| input | problem | exit | written | what the user reads | ok |")
        print("|---|---|---|---|---|---|")
        for r in res["bad_inputs"]:
            said = (r["stderr"][-1] if r["kind"] == "error" and r["stderr"]
                    else "; ".join(r["warnings"]) or "(no warning)")
            said = re.sub(r"/\S*?/case/", "", said).replace("|", "\\|")  # file names
            print(f"| {r['group']} | {r['what']} | {r['exit']} | {'yes' if r['written'] else 'no'}"
                  f" | {said} | {'yes' if r['ok'] else 'NO'} |")
    if "stress" in res:
        print("\n## stress: neo-Hookean box (E 5000 Pa), uniform traction on the patch")
        print("| traction (Pa) | force (N) | converged | Newton iterations | load stepping "
              "| max \\|u\\| (m) | inverted tets | warnings | time (s) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in res["stress"]["rows"]:
            u = f"{r['max_displacement_m']:.4g}" if r["max_displacement_m"] is not None else "-"
            w = len(r["warnings"]) if r["converged"] else "-"
            inv = r["inverted_tets"] if r["converged"] else "-"
            print(f"| {r['traction_pa']:.4g} | {r['force_n']:.4g} | {r['converged']} | "
                  f"{r['newton_iterations']} | {'yes' if r['load_stepping'] else 'no'} | {u} | "
                  f"{inv} | {w} | {r['time_s']:.2f} |")
        best, ok = res["stress"]["largest"], res["stress"]["largest_plausible"]
        if best:
            print(f"largest force handled (Newton converged): {best['force_n']:.4g} N "
                  f"(traction {best['traction_pa']:.4g} Pa)")
        if ok:
            print(f"largest force with a plausible state (no warning: displacement, strain, "
                  f"inversion): {ok['force_n']:.4g} N (traction {ok['traction_pa']:.4g} Pa)")
        failed = [r for r in res["stress"]["rows"] if not r["converged"]]
        if failed:
            print(f"first failure: {failed[0]['error']}")
    if "faults" in res:
        print("\n## solver faults: neo-Hookean box, L-BFGS-B from zero, first trial N times "
              "the true control")
        print("| first trial | max load steps | on a failed trial | success | iterations "
              "| failed trials | force error | time (s) |")
        print("|---|---|---|---|---|---|---|---|")
        for r in res["faults"]:
            print(f"| {r['first_trial']}x | {r['max_load_steps']} | "
                  f"{'backtrack' if r['backtrack'] else 'stop'} | {r['success']} | "
                  f"{r['iterations']} | {r['failed_trials']} | {r['force_error']:.2%} | "
                  f"{r['time_s']:.1f} |")
    if "track" in res:
        t = res["track"]
        print(f"\n## track of {t['steps']} steps killed (SIGKILL) and resumed")
        print("| kills | runs | steps lost | rows at the end | max force diff (rel) "
              "| max displacement diff (rel) | uninterrupted (s) |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {len(t['kills'])} | {t['runs']} | {t['steps_lost']} | {t['rows']} | "
              f"{t['force_rel_diff']:.3g} | {t['displacement_rel_diff']:.3g} | "
              f"{t['uninterrupted_s']:.1f} |")
        print("steps in forces.csv before each kill -> steps on disk after it: "
              + ", ".join(f"{e['rows_before_kill']} -> {e['steps_on_disk']}"
                          for e in t["kills"]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--skip-bad", action="store_true")
    p.add_argument("--skip-stress", action="store_true")
    p.add_argument("--skip-faults", action="store_true")
    p.add_argument("--skip-track", action="store_true")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--kills", type=int, default=5)
    a = p.parse_args(argv)
    res = {}
    with tempfile.TemporaryDirectory(prefix="liverreg-robustness-") as tmp:
        work = Path(tmp)
        if not a.skip_bad:
            res["bad_inputs"] = bad_inputs(work / "bad")
        if not a.skip_stress:
            res["stress"] = stress(work / "stress")
        if not a.skip_faults:
            res["faults"] = faults(work / "faults")
        if not a.skip_track:
            res["track"] = killed_track(work / "track", a.steps, a.kills)
    print_tables(res)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2, default=str) + "\n")
    failed = [r["what"] for r in res.get("bad_inputs", []) if not r["ok"]]
    return 1 if failed else 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
