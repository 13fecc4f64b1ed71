"""Force tracking on the paper's published sequences (Mestdagh & Cotin 2022, Table 2).

Every sequence is registered on mesh-remeshed (the data were generated on
mesh-default: no inverse crime) with its remeshed admissible zone, the nodal
control for the linear model (the paper's) and the l2 traction for the neo-Hookean
one (``--control``, see `AUTO_CONTROL`), and the `Tracker`'s defaults (the paper's
sequence stopping rule, warm starts). Prints, per sequence: evaluations per update,
mean update time excluding the first cloud (a cold start), mean relative error of
the resultant
|f - f_true| / |f_true| (over the updates, as the authors average it, and over
every step; a step whose true force is zero, the last of the neo-Hookean s5, is left
out of it and its force given in the JSON), converged steps and the set-up time.

Usage:
    .venv/bin/python benchmarks/force_sequences.py [--data DIR] [--model linear neohookean]
        [--sequences s1 s2 ...] [--steps N] [--first-step gauss-newton|unit]
        [--linearised auto|on|off] [--control auto|nodal|l2|h1]
        [--held-out N [--seed S] [--held-out-dir DIR]]
        [--json FILE]

``--held-out N``: instead of the published sequences, N sequences made like them
(`liverreg.synthetic.generate_force_sequence`: another tool place, direction, size
and path per seed, generated on mesh-default with the model's material and the
recipe its published sequences show (`RECIPES`), registered on mesh-remeshed with
its anterior nodes within 1.5 tool radii as the admissible zone), seeds S, S+1, ...
(default 1); a seed whose pull cannot be made (beyond the recipe's largest force,
or a failed solve) is reported and the next one drawn. They are written to DIR
(default a temporary folder) in the published layout.

``--linearised``: the `Tracker`'s linearised steps (default "auto": on for the
neo-Hookean model); "off" runs L-BFGS-B on Phi itself, for a side-by-side comparison.

On several cores: ``mpirun -n 2 .venv/bin/python benchmarks/force_sequences.py ...`` (the mesh
distributed, PETSc's solves and the closest-point queries divided among the ranks);
rank 0 prints and writes, the CPU time is summed over the ranks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

import liverreg as lr

ROOT = Path(__file__).resolve().parents[1]
COMM = MPI.COMM_WORLD
MATERIALS = {"linear": lambda: lr.LinearElastic(20000.0, 0.45),
             "neohookean": lambda: lr.NeoHookean(4500.0, 0.49)}
#: what the authors' code gives on this machine kind (s1..s5), from the data's README
AUTHORS = {"linear": {"ms": [710, 440, 510, 680, 700], "evals": [11.1, 6.7, 8.0, 10.9, 11.4],
                      "err": [8.6, 6.7, 4.0, 3.8, 8.4]}}


LINEARISED = {"auto": "auto", "on": True, "off": False}
#: --control auto: the paper's nodal forces for the linear model; for a hyperelastic
#: one the l2 traction, whose steps are tractions rather than forces on single nodes
#: (a point force on a hyperelastic body has no finite-energy equilibrium, and near
#: one the discrete body has limit points; see benchmarks/README.md)
AUTO_CONTROL = {"linear": "nodal", "neohookean": "l2"}
#: --held-out: `liverreg.synthetic.SEQUENCE_RECIPE` (drawn from the published
#: neo-Hookean sequences) with, for the linear model, what its published sequences
#: show instead: 3-7 tool nodes within 5-7 mm, the tool moved by 48-74 mm by 5-8.7 N,
#: a size within 10 % and a turn of 1-7 degrees over the 50 frames, never let go, and
#: an admissible zone within 2.2-4 tool radii (18-27 remeshed nodes)
RECIPES = {"neohookean": {},
           "linear": {"tool_radius": (0.005, 0.007), "admissible": 3.0,
                      "tool_displacement": (0.045, 0.075),
                      "max_force": 12.0, "growth": (0.9, 1.1), "release": 0.0,
                      "turn": (0.0, 8.0)}}


def run_sequence(data: Path, model_name: str, seq: str, steps: int | None, first_step: str,
                 linearised: str = "auto", sdir: Path | None = None, control: str = "nodal",
                 trial_load_steps: int | None = None, gtol: float | None = None,
                 scale_start: bool = False):
    mesh = data / "liver" / "mesh-remeshed"
    sdir = sdir or data / "liver" / "sequences" / model_name / seq
    t0 = time.perf_counter()
    body = lr.load_mesh(mesh / "liver.msh", fixed=mesh / "dirichlet-vertices.npy",
                        loaded=sdir / "forces-vertices-remeshed.npy",
                        matching=mesh / "matching-triangles.npy")
    t_mesh = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = lr.ForwardModel(body, MATERIALS[model_name]())
    control = lr.control.make_control(body, control)
    extra = {} if trial_load_steps is None else {"trial_load_steps": trial_load_steps}
    if gtol is not None:
        extra["gtol"] = gtol
    if scale_start:
        extra["scale_start"] = True
    tracker = lr.Tracker(model, control, first_step=first_step,
                         linearised=LINEARISED[linearised], **extra)
    t_model = time.perf_counter() - t0
    clouds = sorted((sdir / "pointclouds").glob("pc*.txt"))[:steps]
    truth = np.load(sdir / "true-forces.npy")[: len(clouds)]
    points = [np.loadtxt(c) for c in clouds]  # file reading is not the tracker's time
    out = tracker.run(points[:1], progress=False)
    # CPU seconds of this process as well as wall time: on a shared machine the
    # wall time of a 20 ms update depends on the other processes
    cpu0 = time.process_time()
    out += tracker.run(points[1:], progress=False)
    cpu = COMM.allreduce(time.process_time() - cpu0) / max(len(points) - 1, 1)
    # a relative error is undefined where the true force is zero (s5 ends with the
    # tool let go): those steps are left out of it and their error given in newtons
    zero = np.linalg.norm(truth, axis=1) == 0
    err = np.array([np.linalg.norm(s.force - f) / np.linalg.norm(f) if not z else np.nan
                    for s, f, z in zip(out, truth, zero, strict=True)])
    err_zero = [float(np.linalg.norm(s.force)) for s, z in zip(out, zero, strict=True) if z]
    upd = out[1:] if len(out) > 1 else out
    return {
        "model": model_name, "sequence": seq, "steps": len(out),
        "control": control.inner_product, "gtol": tracker.gtol,
        "scale_start": tracker.scale_start,
        "ms_per_update": 1e3 * float(np.mean([s.time for s in upd])),
        "ms_max_update": 1e3 * float(np.max([s.time for s in upd])),
        "cpu_ms_per_update": 1e3 * cpu if len(out) > 1 else None,
        "evaluations_per_update": float(np.mean([s.evaluations for s in upd])),
        "newton_per_update": float(np.mean([s.newton_iterations for s in upd])),
        "linearised": tracker.linearised,
        "linearisations_per_update": float(np.mean([s.linearisations for s in upd])),
        "linearised_evaluations_per_update": float(
            np.mean([s.linearised_evaluations for s in upd])),
        "error_percent": 100 * float(np.nanmean(err[1:] if len(err) > 1 else err)),
        "error_percent_all_steps": 100 * float(np.nanmean(err)),
        "zero_force_steps": int(zero.sum()), "force_at_zero_N": err_zero,
        "converged_steps": int(sum(s.converged for s in out)),
        "failed_steps": int(sum(s.failed for s in out)),
        "setup_s": t_model + tracker.setup_time, "mesh_read_s": t_mesh, "ranks": COMM.size,
        "first_update_s": out[0].time,
        "reasons": sorted({s.reason for s in out}),
        "forward_reasons": sorted({s.forward_reason for s in out if s.forward_reason}),
        "misfit_queries": dict(tracker.rf.misfit.queries),
    }


def held_out_sequences(data: Path, model_name: str, count: int, seed: int, steps: int,
                       out: Path, say) -> list[tuple[str, Path]]:
    """Make ``count`` sequences like the published ones on mesh-default (rank 0 writes
    them), seeds from ``seed`` on, skipping the draws that cannot be made."""
    from liverreg.forward import ConvergenceError
    from liverreg.mesh import read_mesh_file
    from liverreg.synthetic import admissible_nodes, generate_force_sequence

    gen, rec = data / "liver" / "mesh-default", data / "liver" / "mesh-remeshed"
    P, T, _, _ = read_mesh_file(gen / "liver.msh")
    Q, _, _, _ = read_mesh_file(rec / "liver.msh")
    fixed, match = np.load(gen / "dirichlet-vertices.npy"), np.load(gen / "matching-triangles.npy")
    match_rec = np.load(rec / "matching-triangles.npy")
    made, s = [], seed
    while len(made) < count:
        t0 = time.perf_counter()
        try:
            sq = generate_force_sequence(P, T, fixed, match, MATERIALS[model_name](), s,
                                         steps=steps, recipe=RECIPES[model_name],
                                         source="mesh-default")
        except (ValueError, ConvergenceError) as e:
            say(f"# seed {s}: not made ({e})")
            s += 1
            continue
        name = f"h{s}"
        adm = admissible_nodes(Q, match_rec, sq.tool_centre,
                               sq.metadata["recipe"]["admissible"] * sq.tool_radius)
        if COMM.rank == 0:
            sq.save(out / name, admissible=adm)
        COMM.barrier()
        t = sq.metadata["trajectory"]
        path = "let go" if t["release"] else f"x{t['growth']:.2f}"
        say(f"# {name}: tool {len(sq.tool_nodes)} nodes, admissible {len(adm)}, first force "
            f"{t['first_force_N']:.2f} N at {t['angle_to_normal_deg']:.0f} deg to the normal, "
            f"turning {t['turn_deg']:.0f} deg, "
            f"{path}, peak displacement "
            f"{1e3 * sq.metadata['peak_displacement']:.0f} mm; made in "
            f"{time.perf_counter() - t0:.1f} s")
        made.append((name, out / name))
        s += 1
    return made


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=os.environ.get(
        "LIVERREG_DATA", str(ROOT.parent / "shared" / "data" / "mestdagh2022")),
        help="the published data (default $LIVERREG_DATA, else ../shared/data/mestdagh2022)")
    p.add_argument("--model", nargs="+", default=["linear", "neohookean"],
                   choices=sorted(MATERIALS))
    p.add_argument("--sequences", nargs="+", default=[f"s{i}" for i in range(1, 6)])
    p.add_argument("--steps", type=int, default=None, help="clouds per sequence (all: 50)")
    p.add_argument("--first-step", default="gauss-newton", choices=lr.tracking.FIRST_STEPS)
    p.add_argument("--linearised", default="auto", choices=sorted(LINEARISED))
    p.add_argument("--control", default="auto",
                   choices=("auto", *lr.control.CONTROLS),
                   help="the control's inner product (h1: liverreg.control.SobolevControl at "
                   "the loaded zone's mean edge length; default auto: nodal, the paper's, for "
                   "the linear model, l2 for the neo-Hookean one)")
    p.add_argument("--trial-load-steps", type=int, default=None, metavar="N",
                   help="the Tracker's trial_load_steps (default: the Tracker's, 1)")
    p.add_argument("--gtol", type=float, default=None, metavar="G",
                   help="the sequence rule's factor (default: the Tracker's, the paper's 5e-4)")
    p.add_argument("--scale-start", action="store_true",
                   help="the Tracker's scale_start (each frame from the last control scaled "
                   "to fit its cloud; default off, the Tracker's)")
    p.add_argument("--held-out", type=int, default=0, metavar="N",
                   help="N sequences made like the published ones instead of them")
    p.add_argument("--seed", type=int, default=1, help="first seed of --held-out")
    p.add_argument("--held-out-dir", default=None, metavar="DIR",
                   help="where --held-out writes its sequences, one folder per model "
                   "(DIR/MODEL/hSEED; default a temporary folder)")
    p.add_argument("--json", default=None, help="write the figures to this file")
    args = p.parse_args(argv)
    say = print if COMM.rank == 0 else (lambda *a, **k: None)
    data = Path(args.data)
    if not (data / "liver" / "mesh-remeshed").is_dir():
        sys.exit(f"published data not found at {data} (give --data DIR or set "
                 "LIVERREG_DATA): nothing measured")
    say(f"# liverreg force tracking, mesh-remeshed, control {args.control} "
        f"({', '.join(f'{m} {AUTO_CONTROL[m]}' for m in args.model)} when auto), first step "
        f"{args.first_step}, linearised steps {args.linearised}; "
        f"{time.strftime('%Y-%m-%d')} on {platform.node()}")
    say(f"# load average at the start: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
        f"{COMM.size} MPI rank(s)")
    say("| model | seq | steps | evals/update | Newton its/update | ms/update (max) | "
        "CPU ms/update | error % (all steps) | converged | set-up s | "
        "authors: ms, evals, error % |")
    say("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    tmp = None
    if args.held_out:
        import tempfile
        tmp = tempfile.TemporaryDirectory() if args.held_out_dir is None else None
        out = Path(args.held_out_dir or tmp.name)
    for model_name in args.model:
        if args.held_out:
            # 50 frames, as published: --steps takes the first ones, at the same pace
            todo = held_out_sequences(data, model_name, args.held_out, args.seed, 50,
                                      out / model_name, say)
        else:
            todo = [(seq, None) for seq in args.sequences]
        for seq, sdir in todo:
            r = run_sequence(data, model_name, seq, args.steps, args.first_step,
                             args.linearised, sdir,
                             AUTO_CONTROL[model_name] if args.control == "auto" else args.control,
                             args.trial_load_steps, args.gtol, args.scale_start)
            rows.append(r)
            a = AUTHORS.get(model_name)
            i = int(seq[1:]) - 1 if sdir is None else -1
            ref = (f"{a['ms'][i]}, {a['evals'][i]}, {a['err'][i]}" if a and 0 <= i < 5 else "-")
            say(f"| {model_name} | {seq} | {r['steps']} | {r['evaluations_per_update']:.1f} | "
                f"{r['newton_per_update']:.1f} | "
                f"{r['ms_per_update']:.1f} ({r['ms_max_update']:.0f}) | "
                f"{r['cpu_ms_per_update'] or float('nan'):.1f} | "
                f"{r['error_percent']:.2f} ({r['error_percent_all_steps']:.2f}) | "
                f"{r['converged_steps']}/{r['steps']} | {r['setup_s']:.2f} | {ref} |",
                flush=True)
    for model_name in args.model:
        sel = [r for r in rows if r["model"] == model_name]
        say(f"{model_name}: mean error {np.mean([r['error_percent'] for r in sel]):.2f} %, "
            f"mean update {np.mean([r['ms_per_update'] for r in sel]):.1f} ms")
    say(f"# load average at the end: {os.getloadavg()[0]:.2f}")
    if args.json and COMM.rank == 0:
        Path(args.json).write_text(json.dumps({"sequences": rows, "first_step": args.first_step,
                                               "linearised": args.linearised,
                                               "control": args.control,
                                               "trial_load_steps": args.trial_load_steps,
                                               "held_out": args.held_out,
                                               "seed": args.seed if args.held_out else None,
                                               "date": time.strftime("%Y-%m-%d"),
                                               "load_average": os.getloadavg()[0]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
