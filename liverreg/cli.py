"""The ``liverreg`` command line: register, track, synth, mesh, demo.

A face over the library (the library never imports it). Every command exits 0 on
success; otherwise non-zero with one line on stderr naming the input and the
problem (``--debug`` adds the traceback). Under ``mpirun`` every rank computes,
rank 0 prints and writes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]  # the source tree: meshes/ and demos/
log = logging.getLogger("liverreg.cli")

UNITS = {"m": 1.0, "mm": 1e-3}
MATERIAL_NAMES = {"linear": "linear", "svk": "svk", "neo-hookean": "neohookean",
                  "neohookean": "neohookean"}
MATERIAL_TITLES = {"linear": "linear elastic", "svk": "Saint Venant-Kirchhoff",
                   "neohookean": "neo-Hookean"}
DEMOS = {"force": "force_estimation.py", "sparse": "sparse_registration.py",
         "hyperelastic": "hyperelastic.py", "forward": "forward_phantom.py"}
DEFAULT_DEMOS = ("force", "sparse")
SYNTH_KINDS = ("sparse", "sequence")
SEQUENCE_STEPS = 50  # the published sequences' length

EXAMPLES = {
    "register": """example:
  liverreg register --mesh liver.msh --fixed fixed --loaded "ball:0.02,0.1,0,0.02" \\
      --matching matching --cloud pc.txt --young 4500 --out result --png
  liverreg register --scene scene.toml --max-iter 50 --out result --force""",
    "track": """example:
  liverreg track --mesh liver.msh --fixed fixed --loaded loaded --matching matching \\
      --clouds pc01.txt pc02.txt pc03.txt --young 4500 --out seq --png --truth forces.npy
  # interrupted (Ctrl-C, killed)? the same command with --resume continues it""",
    "synth": """sparse (the default): one partial, noisy cloud of the seen face deformed by contact
loads on the hidden one, interior targets and their truth (liverreg.synthetic.
generate_sparse_case). sequence: a tool pulling on the matching surface, one cloud
per frame and the true force of each (generate_force_sequence, drawn like the
published sequences). Each prints the command that registers what it made.

example:
  liverreg synth --mesh meshes/phantom.msh --out case1
  liverreg synth sequence --material neo-hookean --young 4500 --poisson 0.49 \\
      --steps 20 --noise 0.0002 --out seq1""",
    "mesh": """example:
  liverreg mesh phantom --size 0.01 --out phantom.msh
  liverreg mesh box --lx 0.1 --ly 0.05 --lz 0.05 --size 0.0125 --out box.msh""",
    "demo": """example:
  liverreg demo                 # the force-estimation and sparse-registration demos
  liverreg demo hyperelastic --out output""",
}


class CLIError(Exception):
    """An error a user caused: printed as one line, without a traceback."""


# -- argument parsing ------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise CLIError(f"{message} (see {self.prog} --help)")


def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("output and logging")
    g.add_argument("--out", metavar="DIR", help="result folder (required)")
    g.add_argument("--force", action="store_true", default=None,
                   help="replace an existing --out")
    g.add_argument("--png", action="store_true", default=None, help="also write pictures")
    g.add_argument("--quiet", action="store_true", default=None, help="print nothing on success")
    g.add_argument("--verbose", action="store_true", default=None,
                   help="log every iteration (and the JIT compiler)")
    g.add_argument("--debug", action="store_true", help="a traceback with errors")


def _scene_options(p: argparse.ArgumentParser, track: bool) -> None:
    g = p.add_argument_group("inputs (flags override --scene)")
    g.add_argument("--scene", metavar="FILE", help="a TOML scene file (see liverreg.scene)")
    g.add_argument("--mesh", metavar="FILE", help="tetrahedral mesh (gmsh .msh, .vtu, .xdmf...)")
    zone = ("a gmsh physical group name or tag:N, a node-index or triangle file (.npy/.txt), "
            "or a selector box:x0,y0,z0,x1,y1,z1 | ball:cx,cy,cz,r | normal:dx,dy,dz,deg, "
            "joined by & to intersect")
    g.add_argument("--fixed", metavar="ZONE", help=f"clamped zone: {zone} (default: group "
                   "'fixed')")
    g.add_argument("--loaded", metavar="ZONE", help="where the load acts (default: group "
                   "'loaded')")
    g.add_argument("--matching", metavar="ZONE", help="the surface the cloud sees (default: "
                   "group 'matching')")
    if track:
        g.add_argument("--clouds", metavar="FILE", nargs="+",
                       help="point clouds in order (.txt .xyz .csv .pts .asc .npy .ply .vtk .vtp "
                       ".vtu)")
        g.add_argument("--resume", action="store_true", default=None,
                       help="continue an interrupted run of the same command from its last "
                       "completed step (kept in the hidden .OUT.partial-* folder)")
        g.add_argument("--truth", metavar="FILE",
                       help="true forces (k x 3, .npy or text; in the clouds' frame, as the "
                            "forces written are) drawn with --png")
        g.add_argument("--scale-start", action="store_true", default=None,
                       help="start each frame from the last estimate scaled to fit its cloud "
                       "(a hyperelastic pull that grows or lets go: lower errors, up to 78 %% "
                       "more Newton iterations; see README)")
    else:
        g.add_argument("--cloud", metavar="FILE",
                       help="point cloud (.txt .xyz .csv .pts .asc .npy .ply .vtk .vtp .vtu)")
        g.add_argument("--noise", metavar="auto|cv|SIGMA",
                       help="a partial, noisy cloud (sparse data): stop the elastic stage at "
                       "the noise level (discrepancy principle), SIGMA per coordinate in "
                       "--units or auto (estimated from the cloud); or cv: no noise level, "
                       "the iteration count cross-validated on 5 patches of the cloud (6 runs "
                       "of the elastic stage, on every core); with --rigid icp the "
                       "pose is refined with the load (see liverreg.sparse)")
    if not track:
        t = p.add_argument_group("targets and baselines")
        t.add_argument("--targets", metavar="FILE", help="points inside the organ (the "
                       "model's frame, --units; .npy or text, x y z a row), e.g. a tumour: "
                       "their registered positions are written (targets.npy, the cloud's "
                       "frame)")
        t.add_argument("--targets-true", metavar="FILE", help="their true positions (the "
                       "cloud's frame, --units, the same order): the target registration "
                       "error of the registration and of its baselines (no registration, "
                       "the rigid fit alone, --springs), side by side")
        t.add_argument("--springs", metavar="K|auto", help="with --noise and a linear "
                       "material, also the fictive-spring baseline (non-rigid ICP on the same "
                       "model): K N/m per cloud point, or auto: the stiffness with the least "
                       "target error on 2 synthetic cases made on this mesh like the cloud "
                       "(liverreg.synthetic; the benchmark's tuning)")
    g.add_argument("--units", choices=sorted(UNITS), help="length unit of every file in and "
                   "out (default m); forces stay in N, tractions in Pa")
    g.add_argument("--mesh-units", choices=sorted(UNITS), help="the mesh's unit, if not --units")
    m = p.add_argument_group("model and solver")
    m.add_argument("--material", choices=sorted(MATERIAL_NAMES), help="constitutive law "
                   "(default linear)")
    m.add_argument("--young", type=float, metavar="PA", help="Young's modulus (Pa), required")
    m.add_argument("--poisson", type=float, metavar="NU", help="Poisson's ratio (default 0.45)")
    m.add_argument("--control", choices=CONTROLS, help="l2: a traction (Pa) on the "
                   "loaded zone; nodal: nodal forces (N); h1: the traction with the "
                   "H1(loaded surface) inner product at the zone's mesh scale, no "
                   "--max-traction (default l2)")
    m.add_argument("--max-traction", type=float, metavar="M", help="bound |each component| "
                   "of the control (Pa for l2, N for nodal)")
    m.add_argument("--loss", choices=LOSSES, help="how the points' distances count: l2 "
                   "(least squares, the default), trimmed (the --trim share of the points "
                   "farthest from the surface left out at each evaluation: for outliers) or "
                   "huber (quadratic up to --huber-delta, then linear)")
    m.add_argument("--trim", type=float, metavar="SHARE", help="with --loss trimmed: the share "
                   "of points left out, in [0, 1) (default 0.1)")
    m.add_argument("--huber-delta", type=float, metavar="LENGTH", help="with --loss huber: "
                   "where the loss turns linear (in --units), e.g. 3 times the noise")
    m.add_argument("--rigid", metavar="icp|none|FILE", help="rigid pre-alignment: a 4x4 "
                   "model-to-cloud transform file, or icp (default none; with track, icp aligns "
                   "to the first cloud, already deformed, which the pose may partly take up: "
                   "give the transform when it is known)")
    m.add_argument("--max-iter", type=int, metavar="N", help="L-BFGS-B iterations at most "
                   "(default 200 for register, 60 with --noise, 1000 per step for track)")
    m.add_argument("--gtol-rel", type=float, metavar="TOL", help="stop when the projected "
                   "gradient falls below TOL times its start (register), or times the "
                   "first cloud's at zero load for every frame (track; default 5e-4)")
    m.add_argument("--petsc-options", metavar='"-key value ..."', help="PETSc options of the "
                   "solver, e.g. \"-pc_factor_mat_solver_type superlu_dist\"")


#: --control: liverreg.control.CONTROLS, spelt out here so that building the parser
#: imports no dolfinx
CONTROLS = ("l2", "nodal", "h1")
#: --loss: liverreg.misfit.LOSSES (likewise)
LOSSES = ("l2", "huber", "trimmed")
# max_iter: None leaves the library's default (minimize 200, Tracker 1000, the sparse
# pipeline's time budget liverreg.sparse.MAX_ITERATIONS)
DEFAULTS = {"material": "linear", "poisson": 0.45, "control": "l2", "rigid": "none",
            "gtol_rel": 5e-4, "loss": "l2", "units": "m", "force": False, "png": False,
            "quiet": False, "verbose": False, "resume": False}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="liverreg", description="Elastic registration of an organ model "
                     "onto intra-operative point clouds, and force estimation.",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="store_true", help="print the version")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    helps = {"register": "register the model onto one point cloud",
             "track": "register a sequence of clouds (warm starts), forces per step",
             "synth": "make a synthetic case on a mesh: a sparse cloud with targets, or a force "
                      "sequence",
             "mesh": "build the phantom liver or a test mesh with gmsh",
             "demo": "run the demos (force estimation, sparse registration, ...)"}
    ps = {}
    for name, text in helps.items():
        ps[name] = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".",
                                  epilog=EXAMPLES[name],
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
    _scene_options(ps["register"], track=False)
    _common(ps["register"])
    _scene_options(ps["track"], track=True)
    _common(ps["track"])

    s = ps["synth"]
    s.add_argument("kind", nargs="?", choices=SYNTH_KINDS, default="sparse",
                   help="what to make (default sparse)")
    s.add_argument("--mesh", metavar="FILE", help="the generating mesh (default: "
                   "meshes/phantom.msh)")
    s.add_argument("--fixed", metavar="ZONE", help="clamped zone: a group name, tag:N, a "
                   "node-index or triangle file, or a selector (box:, ball:, normal:, in "
                   "--units), as for register (default: group 'fixed')")
    s.add_argument("--loaded", metavar="ZONE", help="sparse: the hidden face the contact "
                   "loads act on (default: group 'loaded'); a sequence draws its tool")
    s.add_argument("--matching", metavar="ZONE", help="the seen face the clouds are drawn on "
                   "(default: group 'matching')")
    s.add_argument("--material", choices=sorted(MATERIAL_NAMES), default="linear",
                   help="generating law (default linear)")
    s.add_argument("--young", type=float, default=4500.0, metavar="PA", help="Young's modulus "
                   "(Pa, default 4500; the load is scaled to a deformation, so only the "
                   "recorded forces depend on it for a linear law, and for a sequence the "
                   "largest first force allowed too, 6 N at 4500 Pa)")
    s.add_argument("--poisson", type=float, default=0.45, metavar="NU",
                   help="Poisson's ratio (default 0.45)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian noise per coordinate, in --units (default 0)")
    s.add_argument("--coverage", metavar="LO,HI",
                   help="sparse: band of the fraction of the seen surface's area (default "
                   "0.28,0.36)")
    s.add_argument("--misalign", action="store_true", help="sparse: also move the cloud and "
                   "targets by a random rigid transform (up to 10 degrees and 2 cm)")
    s.add_argument("--steps", type=int, metavar="N", help="sequence: number of frames "
                   f"(default {SEQUENCE_STEPS})")
    s.add_argument("--units", choices=sorted(UNITS), default="m",
                   help="length unit of the files written (default m)")
    s.add_argument("--mesh-units", choices=sorted(UNITS),
                   help="length unit of the mesh file (default: --units for a --mesh, as "
                   "register and track read it; m for the shipped phantom)")
    s.add_argument("--out", metavar="DIR", help="the case folder (required)")
    s.add_argument("--force", action="store_true", help="replace an existing --out")
    s.add_argument("--quiet", action="store_true", help="print nothing on success")
    s.add_argument("--verbose", action="store_true", help="log more")
    s.add_argument("--debug", action="store_true", help="a traceback with errors")

    m = ps["mesh"]
    m.add_argument("kind", choices=("phantom", "box", "cap"), help="what to build")
    m.add_argument("--size", type=float, help="target edge length (m); phantom 0.0075, "
                   "box 0.125, cap 0.012 by default")
    m.add_argument("--lx", type=float, default=1.0, help="box length along x (m, default 1)")
    m.add_argument("--ly", type=float, default=0.5, help="box length along y (m, default 0.5)")
    m.add_argument("--lz", type=float, default=0.5, help="box length along z (m, default 0.5)")
    m.add_argument("--radius", type=float, default=0.05,
                   help="cap: ball radius (m, default 0.05)")
    m.add_argument("--cut-height", type=float, default=-0.02,
                   help="cap: plane height (m, default -0.02)")
    m.add_argument("--out", metavar="FILE", required=True, help="the .msh file to write")
    m.add_argument("--force", action="store_true", help="replace an existing file")
    m.add_argument("--quiet", action="store_true", help="print nothing on success")
    m.add_argument("--debug", action="store_true", help="a traceback with errors")

    d = ps["demo"]
    d.add_argument("names", nargs="*", metavar="NAME",
                   help=f"which: {', '.join(DEMOS)} (default: {' '.join(DEFAULT_DEMOS)})")
    d.add_argument("--out", metavar="DIR", default="output",
                   help="where the demos write (default output/)")
    d.add_argument("--quick", action="store_true", help="small settings (as the tests run)")
    d.add_argument("--quiet", action="store_true", help="print only the summary lines")
    d.add_argument("--debug", action="store_true", help="a traceback with errors")
    return parser


# -- small parsers ---------------------------------------------------------------------
def parse_floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise CLIError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise CLIError(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return vals


def parse_zone(spec, option: str, length_scale: float = 1.0):
    """A zone option to what `liverreg.load_mesh` takes (coordinates scaled to metres)."""
    import liverreg as lr

    if spec is None or isinstance(spec, int):
        return spec
    spec = str(spec).strip()
    if "&" in spec:
        parts = [parse_zone(s, option, length_scale) for s in spec.split("&")]
        if not all(isinstance(p, lr.zones.Selector) for p in parts):
            raise CLIError(f"{option} {spec!r}: only selectors (box:, ball:, normal:) can be "
                           "joined with &")
        out = parts[0]
        for p in parts[1:]:
            out = out & p
        return out
    head, _, rest = spec.partition(":")
    head = head.lower()
    if head == "tag":
        try:
            return int(rest)
        except ValueError:
            raise CLIError(f"{option} {spec!r}: tag:N needs an integer N") from None
    if head == "box":
        v = np.array(parse_floats(rest, 6, f"{option} {spec!r}")) * length_scale
        if np.any(v[:3] > v[3:]):
            raise CLIError(f"{option} {spec!r}: box:x0,y0,z0,x1,y1,z1 needs x0 <= x1, y0 <= y1, "
                           "z0 <= z1")
        return lr.Box(tuple(v[:3]), tuple(v[3:]))
    if head == "ball":
        v = np.array(parse_floats(rest, 4, f"{option} {spec!r}")) * length_scale
        if not v[3] > 0:
            raise CLIError(f"{option} {spec!r}: the radius must be positive")
        return lr.Ball(tuple(v[:3]), float(v[3]))
    if head == "normal":
        v = parse_floats(rest, 4, f"{option} {spec!r}")
        if not np.linalg.norm(v[:3]) > 0 or not 0 <= v[3] <= 180:
            raise CLIError(f"{option} {spec!r}: normal:dx,dy,dz,deg needs a non-zero direction "
                           "and an angle in [0, 180]")
        return lr.NormalCone(tuple(v[:3]), v[3])
    return spec  # a group name or a file: liverreg.zones resolves it


def parse_petsc_options(text: str | None) -> dict:
    """"-key value -flag ..." -> {"key": "value", "flag": None}."""
    from .pointcloud import _is_number

    if not text:
        return {}
    try:
        words = shlex.split(text)
    except ValueError as e:  # an unbalanced quote
        raise CLIError(f"--petsc-options {text!r}: {e}") from None
    out, key = {}, None
    for w in words:
        if w.startswith("-") and not _is_number(w):
            key = w.lstrip("-")
            if not key:
                raise CLIError(f"--petsc-options: a lone dash in {text!r}")
            out[key] = None
        elif key is None:
            raise CLIError(f"--petsc-options: {w!r} is not after an -option in {text!r}")
        elif out[key] is not None:
            raise CLIError(f"--petsc-options: two values for -{key} in {text!r}")
        else:
            out[key] = w
    return out


def read_matrix(path: str, length_scale: float) -> np.ndarray:
    """A 4x4 rigid transform (model to cloud frame) from a .npy or text file, in metres."""
    from .rigid import as_transform

    p = Path(path)
    if not p.is_file():
        raise CLIError(f"--rigid {path}: neither icp, none nor an existing file")
    try:
        T = np.load(p) if p.suffix == ".npy" else np.loadtxt(
            p, delimiter="," if "," in p.read_text() else None, ndmin=2)
    except Exception as e:  # noqa: BLE001 - say which file and why
        raise CLIError(f"--rigid {path}: cannot read a 4x4 matrix ({e})") from None
    try:
        T = as_transform(T).copy()
    except ValueError as e:
        raise CLIError(f"--rigid {path}: {e}") from None
    T[:3, 3] *= length_scale
    return T


def read_truth(path: str) -> np.ndarray:
    from .pointcloud import read_cloud

    if not Path(path).is_file():
        raise CLIError(f"--truth {path}: file not found")
    try:
        return read_cloud(path)  # a (k, 3) array of numbers, in N
    except ValueError as e:
        msg = str(e).replace("a point cloud must be", "true forces must be")
        raise CLIError(f"--truth {path}: {msg} (one row of fx fy fz, N, a cloud)") from None


# -- the set-up shared by register and track -------------------------------------------
class Settings:
    """The options of a run after the scene file and the defaults are applied."""

    def __init__(self, args: argparse.Namespace, track: bool):
        from .scene import KEYS, load_scene

        values = {k: v for k, v in vars(args).items()}
        if args.scene:
            allowed = set(KEYS) - ({"cloud", "noise", "targets", "targets_true", "springs"}
                                   if track else {"clouds", "truth", "scale_start"})
            for k, v in load_scene(args.scene, allowed).items():
                if values.get(k) is None:
                    values[k] = v
        for k, v in DEFAULTS.items():
            if values.get(k) is None:
                values[k] = v
        # recorded in a run's inputs only when on: a run of a release without the option
        # (or one whose scene says false) resumes as the same run
        values["scale_start"] = True if values.get("scale_start") else None
        self.__dict__.update(values)
        if self.verbose and not args.verbose:  # verbose = true in the scene file
            _setup_logging(True)
        for key in ("units", "mesh_units"):
            if values.get(key) is not None and values[key] not in UNITS:
                raise CLIError(f"{key.replace('_', '-')} must be one of "
                               f"{', '.join(UNITS)}, got {values[key]!r}")
        self.length_scale = UNITS[self.units]
        self.mesh_scale = UNITS[values.get("mesh_units") or self.units]
        if not self.mesh:
            raise CLIError("give --mesh FILE (or mesh = ... in --scene)")
        if not self.out:
            raise CLIError("give --out DIR, the result folder")
        if self.young is None:
            raise CLIError("give --young, Young's modulus in Pa (no default: the forces "
                           "scale with it)")
        if track and not self.clouds:
            raise CLIError("give --clouds FILE... (the sequence, in order)")
        if not track and not self.cloud:
            raise CLIError("give --cloud FILE")
        if self.max_iter is not None and self.max_iter < 1:
            raise CLIError(f"--max-iter must be >= 1, got {self.max_iter}")
        if not self.gtol_rel > 0:
            raise CLIError(f"--gtol-rel must be > 0, got {self.gtol_rel}")
        self.noise_m = None  # --noise in metres; "auto": estimated; "cv": cross-validated
        if not track and values.get("noise") is not None:
            text = str(self.noise).strip().lower()
            if text in ("auto", "cv"):
                self.noise_m = text
            else:
                try:
                    self.noise_m = float(text) * self.length_scale
                except ValueError:
                    raise CLIError(f"--noise {self.noise!r}: give auto, cv or a number") from None
                if not (np.isfinite(self.noise_m) and self.noise_m >= 0):
                    raise CLIError(f"--noise {self.noise!r}: must be >= 0")
        self.spring_stiffness = None  # --springs: N/m per point, or "auto"
        if not track:
            self._check_target_options()
        if self.max_traction is not None and not self.max_traction > 0:
            raise CLIError(f"--max-traction must be > 0, got {self.max_traction}")
        if self.control not in CONTROLS:
            raise CLIError(f"--control {self.control!r}: choose one of {', '.join(CONTROLS)}")
        if self.control == "h1" and self.max_traction is not None:
            raise CLIError("--max-traction with --control h1: bounds on the traction are no "
                           "simple bounds in the h1 control's optimiser variable; use l2")
        if str(self.material).lower() not in MATERIAL_NAMES:
            raise CLIError(f"--material {self.material!r}: choose one of "
                           f"{', '.join(sorted(MATERIAL_NAMES))}")
        self.misfit_options = self._loss_options()
        if (self.noise_m is not None and self.loss == "huber"
                and str(self.rigid).lower() == "icp"):
            # (the library's refusal, said in the command line's flags)
            raise CLIError("--loss huber with --noise and --rigid icp: the pose is then fitted "
                           "with the load by a least-squares ICP, which a Huber loss cannot "
                           "go with; use --loss trimmed, or give the pose (--rigid none, or "
                           "a 4x4 transform file)")
        self.petsc = parse_petsc_options(self.petsc_options)
        self.rigid_report = None  # what --rigid icp found
        if self.png:
            try:
                import matplotlib  # noqa: F401
            except ImportError:
                raise CLIError("--png needs matplotlib (Debian: python3-matplotlib)") from None

    def _loss_options(self) -> dict:
        """`Misfit`'s loss options from --loss, --trim and --huber-delta (in metres)."""
        loss, trim, delta = self.loss, self.__dict__.get("trim"), self.__dict__.get("huber_delta")
        if loss not in LOSSES:
            raise CLIError(f"--loss {loss!r}: choose one of {', '.join(LOSSES)}")
        if trim is not None and loss != "trimmed":
            raise CLIError(f"--trim is for --loss trimmed (the loss is {loss})")
        if delta is not None and loss != "huber":
            raise CLIError(f"--huber-delta is for --loss huber (the loss is {loss})")
        if loss == "trimmed":
            trim = self.trim = 0.1 if trim is None else trim  # (the report says the default)
            if not 0 <= trim < 1:
                raise CLIError(f"--trim must be in [0, 1), got {trim}")
            return {"loss": loss, "trim": float(trim)}
        if loss == "huber":
            if delta is None:
                raise CLIError("--loss huber needs --huber-delta (in --units): where the "
                               "loss turns linear, e.g. 3 times the noise")
            if not (np.isfinite(delta) and delta > 0):
                raise CLIError(f"--huber-delta must be finite and > 0, got {delta}")
            return {"loss": loss, "delta": float(delta) * self.length_scale}
        return {"loss": loss}

    def _check_target_options(self) -> None:
        if self.__dict__.get("targets_true") and not self.__dict__.get("targets"):
            raise CLIError("--targets-true needs --targets (the same targets in the model's "
                           "frame, before the deformation)")
        spec = self.__dict__.get("springs")
        if spec is None:
            return
        if self.noise_m is None:
            raise CLIError("--springs is a baseline of the sparse-data pipeline: give --noise "
                           "(auto, cv or a level) too")
        if not self.__dict__.get("targets"):
            raise CLIError("--springs is compared with the registration on targets: give "
                           "--targets (and --targets-true for their errors)")
        if MATERIAL_NAMES.get(str(self.material).lower()) != "linear":
            raise CLIError(f"--springs: the fictive-spring baseline needs the linear material "
                           f"(--material linear), not {self.material}")
        text = str(spec).strip().lower()
        if text == "auto":
            self.spring_stiffness = "auto"
            return
        try:
            k = float(text)
        except ValueError:
            raise CLIError(f"--springs {spec!r}: give auto or a stiffness in N/m per cloud "
                           "point") from None
        if not (np.isfinite(k) and k > 0):
            raise CLIError(f"--springs {spec!r}: the stiffness must be finite and > 0 (N/m per "
                           "point)")
        self.spring_stiffness = k

    def inputs(self) -> dict:
        keys = ["scene", "mesh", "fixed", "loaded", "matching", "cloud", "clouds", "truth",
                "material", "young", "poisson", "control", "max_traction", "rigid", "max_iter",
                "gtol_rel", "loss", "trim", "huber_delta", "noise", "petsc_options", "units",
                "mesh_units", "targets", "targets_true", "springs", "scale_start"]
        out = {k: self.__dict__.get(k) for k in keys if self.__dict__.get(k) is not None}
        if out.get("mesh_units") == out.get("units"):  # said or not, the same run
            out.pop("mesh_units", None)
        return out


#: the sizes (bounding-box diagonal, m) a body may have: outside, the units are off
BODY_SIZES = (1e-3, 10.0)


def _input_files(values) -> list[str]:
    """The files among option values (paths, lists of them), for `output_dir`."""
    out = []
    for v in values:
        for p in (v if isinstance(v, (list, tuple)) else [v]):
            if isinstance(p, (str, os.PathLike)) and os.path.isfile(p):
                out.append(os.fspath(p))
    return out


def _context(label: str, st: Settings | None = None):
    """Prefix the message of a ValueError/OSError with the input it is about (and say a
    cloud's units guess with the run's flags, ``st``)."""
    @contextlib.contextmanager
    def cm():
        try:
            yield
        except CLIError:
            raise
        except (ValueError, OSError, RuntimeError) as e:
            msg = str(e) if st is None else _units_hint(str(e), st)
            # (a message naming the input already, a file, is not prefixed: but a zone's
            # default value, "loaded", is a word of many messages)
            said = label.split()[-1]
            named = said in msg and said not in ("fixed", "loaded", "matching")
            raise CLIError(msg if named else f"{label}: {msg}") from e
    return cm()


def _units_hint(msg: str, st: Settings) -> str:
    """`check_cloud`'s units guess (put for Python) said with the command line's flags."""
    tail = ": the units do not agree"
    if not msg.endswith(tail):
        return msg
    head = msg[: -len(tail)].split(" (is it in ", 1)[0]
    mesh_unit = st.__dict__.get("mesh_units") or st.units
    return (f"{head}{tail}: the clouds were read in {st.units} and the mesh in {mesh_unit} "
            "(--units gives the clouds' unit, --mesh-units the mesh's when it differs)")


def build_model(st: Settings):
    """Mesh, zones, material, forward model and control of a run (collective)."""
    from mpi4py import MPI

    import liverreg as lr
    from liverreg import results

    comm = MPI.COMM_WORLD
    try:
        points, tets, groups, tags = results.on_root(comm, lr.read_mesh_file, st.mesh)
    except lr.MeshError as e:
        raise CLIError(str(e)) from None
    points = points * st.mesh_scale
    _check_body_size(points, tets, st.mesh, st.__dict__.get("mesh_units") or st.units,
                     "are --units/--mesh-units right?")
    zones = {z: parse_zone(getattr(st, z), f"--{z}", st.length_scale)
             for z in ("fixed", "loaded", "matching")}
    try:
        body = lr.create_body(points, tets, groups=groups, group_tags=tags, **zones)
    except lr.ZoneError as e:  # name the option (and its file) rather than the mesh
        raise CLIError(_zone_message(st, str(e))) from e
    except (ValueError, OSError, RuntimeError) as e:
        raise CLIError(f"--mesh {st.mesh}: {e}") from e
    missing = [z for z in ("fixed", "loaded", "matching") if z not in body.zones]
    if missing:
        raise CLIError(_missing_zones(st.mesh, missing, groups, "register and track need "
                                      "fixed, loaded and matching"))
    _check_zone_facets(st, body)
    try:
        mat = lr.material(MATERIAL_NAMES[str(st.material).lower()], st.young, st.poisson)
    except ValueError as e:
        msg = str(e)
        opt = ("--young" if "Young" in msg else "--poisson" if "Poisson" in msg
               else "--material")
        val = {"--young": st.young, "--poisson": st.poisson, "--material": st.material}[opt]
        raise CLIError(f"{opt} {val}: {msg}") from e
    try:
        model = lr.ForwardModel(body, mat, petsc_options=st.petsc)
    except Exception as e:
        if type(e).__name__ == "Error" and type(e).__module__.startswith("petsc4py"):
            raise CLIError(f"--petsc-options {st.petsc_options!r}: PETSc refused them: "
                           f"{_petsc_message(e)}") from e
        raise
    with _context(f"--loaded {st.loaded or 'loaded'}"):
        control = lr.control.make_control(body, st.control)
    return body, tets, model, control


def _missing_zones(mesh: str, missing: list[str], groups: dict | None, need: str) -> str:
    """Zones neither given nor named by the mesh's groups: all of them, with the groups
    the mesh has (a VTU's or Medit's are numbers, not names)."""
    have = (f"its groups are {', '.join(map(repr, groups))}" if groups else
            "it has no groups")
    return (f"--mesh {mesh}: no {', '.join(missing)} zone (no group of that name; {have}): "
            f"{need}; give " + " ".join(f"--{z}" for z in missing)
            + " (a group name, tag:N, a file of indices or a selector)")


def _zone_message(st: Settings, msg: str) -> str:
    """A zone error as the user reads it: the option, its value (a file) and the problem."""
    for z in ("fixed", "loaded", "matching"):
        if msg.startswith(f"{z} zone"):
            spec = getattr(st, z) or z
            rest = msg[len(f"{z} zone"):].lstrip(": ")
            if rest == "is empty":  # (the fixed zone is of nodes, the others of facets)
                rest = (f"selects no node of the mesh {st.mesh}" if z == "fixed" else
                        f"selects no boundary facet (triangle) of the mesh {st.mesh}")
                if any(p.strip().lower().startswith(("box:", "ball:"))
                       for p in str(spec).split("&")):
                    rest += f" (its lengths are read in --units, {st.units}: are they?)"
            return f"--{z} {spec}: {rest}"
    return f"--mesh {st.mesh}: {msg}"


def _check_zone_facets(st: Settings, body, zones=("loaded", "matching")) -> None:
    """Zones that select nodes but no boundary facet, where facets are needed."""
    for z in zones:
        if not len(body.zones[z].triangles):
            raise CLIError(f"--{z} {getattr(st, z) or z}: selects no boundary facet "
                           f"(triangle) of the mesh {st.mesh}, only "
                           f"{len(body.zones[z].nodes)} node(s)")


def _petsc_message(e: Exception) -> str:
    """The lines of a petsc4py error that say what is wrong (not the call stack)."""
    lines = [ln.strip() for ln in str(e).splitlines()]
    said = [ln.removeprefix("[0]").strip() for ln in lines
            if ln and "() at " not in ln and not ln.startswith("error code")]
    code = next((ln for ln in lines if ln.startswith("error code")), "")
    return " ".join(said) + (f" ({code})" if code else "") or str(e)


def petsc_warnings(model, st: Settings) -> list[str]:
    """A warning naming the --petsc-options PETSc never used (after the run)."""
    from .checks import unused_petsc_options

    if not st.petsc:
        return []
    unused = unused_petsc_options(model.prefix, st.petsc)
    if not unused:
        return []
    w = (f"--petsc-options: PETSc never used {' '.join(unused)} (misspelt, or not an option of "
         "this solver; what PETSc's -options_left would print)")
    log.warning(w)
    return [w]


def read_cloud_model_frame(path: str, st: Settings, rigid: np.ndarray | None) -> np.ndarray:
    """A cloud in metres, in the model's frame (the inverse rigid transform applied)."""
    from mpi4py import MPI

    import liverreg as lr
    from liverreg import results

    comm = MPI.COMM_WORLD
    try:
        cloud = results.on_root(comm, lr.read_cloud, path, scale=st.length_scale,
                                units=st.units)
    except lr.CloudError as e:
        raise CLIError(_header_unit_hint(str(e))) from None
    if rigid is not None:
        from .rigid import apply_transform, invert

        cloud = apply_transform(invert(rigid), cloud)
    return cloud


def resolve_rigid(st: Settings, body, first_cloud_path: str) -> np.ndarray | None:
    """The 4x4 model-to-cloud transform (metres), or None."""
    spec = str(st.rigid)
    if spec.lower() == "none":
        return None
    if spec.lower() == "icp":
        from . import rigid as rigid_mod
        cloud = read_cloud_model_frame(first_cloud_path, st, None)  # cloud frame, metres
        tris = body.zones["matching"].triangles
        with _context(f"--rigid icp on {first_cloud_path}"):
            res = rigid_mod.icp(cloud, body.input_points, tris)
        st.rigid_report = {"method": "icp", "rms": res.rms / st.length_scale,
                           "iterations": res.iterations, "converged": bool(res.converged)}
        return np.asarray(res.matrix, dtype=float)  # model frame -> cloud frame
    return read_matrix(spec, st.length_scale)


# -- targets and baselines (register) ---------------------------------------------------
#: the methods a target report compares, in the order printed
TARGET_METHODS = {"none": "no registration", "rigid": "rigid fit alone",
                  "springs": "fictive springs", "optimal-control": "optimal control"}
#: seeds of the synthetic cases `--springs auto` tunes the stiffness on (the benchmark's)
SPRING_TUNING_SEEDS = (9001, 9002)


def _read_points(option: str, path: str, st: Settings) -> np.ndarray:
    """Points of a --targets/--targets-true file, in metres (rank 0's, on every rank)."""
    from mpi4py import MPI

    import liverreg as lr
    from liverreg import results

    if not os.path.exists(path):
        raise CLIError(f"{option} {path}: file not found")
    if not os.path.isfile(path):
        raise CLIError(f"{option} {path}: not a file")
    try:
        return results.on_root(MPI.COMM_WORLD, lr.read_cloud, path, scale=st.length_scale,
                               units=st.units)
    except lr.CloudError as e:
        raise CLIError(_header_unit_hint(f"{option}: {e}".replace("point cloud", "points file"))
                       ) from None


def _header_unit_hint(msg: str) -> str:
    """`read_cloud`'s refusal of a header's unit said with the command line's flags."""
    m = re.search(r"read it in (\S+), or convert it$", msg)
    if m is None:
        return msg
    unit = m.group(1)
    hint = (f"give --units {unit} (and --mesh-units for the mesh's)" if unit in UNITS else
            f"convert it to {' or '.join(UNITS)}, the units the command line reads")
    return msg[: m.start()] + hint


class TargetReport:
    """The targets of a registration: their positions by each method and, given their
    truth, the target registration errors side by side (``--targets``).

    Built from the files alone (read before the mesh: a bad file is said at once);
    `locate` then finds them in the body, before the registration runs."""

    #: a truth spreading this many times more (or less) than the targets is in other
    #: units (a rigid motion keeps their spread, a deformation changes it by a fraction;
    #: cm for mm is 10 times)
    SPAN_RATIO = 3.0
    #: targets spanning less than this fraction of the body are worth a look (m as mm?)
    SMALL_SPAN = 1e-2

    def __init__(self, st: Settings):
        self.st = st
        self.targets = _read_points("--targets", st.targets, st)  # model frame, metres
        self.truth = None
        if st.__dict__.get("targets_true"):
            self.truth = _read_points("--targets-true", st.targets_true, st)  # cloud frame
            if self.truth.shape != self.targets.shape:
                raise CLIError(f"--targets-true {st.targets_true}: {len(self.truth)} points "
                               f"for the {len(self.targets)} of --targets {st.targets} (the "
                               "same targets, in the same order)")
            from liverreg.checks import spread

            a, b = spread(self.targets), spread(self.truth)
            if len(self.targets) > 1 and a > 0 and not (
                    1 / self.SPAN_RATIO <= b / a <= self.SPAN_RATIO):
                raise CLIError(f"--targets-true {st.targets_true}: its points spread {b / a:.3g} "
                               f"times as far as those of --targets {st.targets} (RMS distance "
                               f"to their centroid): the same targets, both in --units "
                               f"({st.units})?")
        self.interp = None
        self.positions: dict[str, np.ndarray] = {}  # method -> (k, 3), cloud frame, metres
        #: "rigid" is the rigid stage's own fit (icp), or the pose given (a file)
        self.pose_given = str(st.rigid).lower() not in ("icp", "none")
        self.springs: dict | None = None

    def locate(self, body) -> None:
        """Each target's cell (collective); warnings for targets outside the mesh or
        spanning a sliver of the body."""
        from liverreg.checks import body_size, spread
        from liverreg.targets import TargetInterpolator

        st, k = self.st, len(self.targets)
        try:
            self.interp = TargetInterpolator(body, self.targets)
        except ValueError as e:
            raise CLIError(f"--targets {st.targets}: {e}") from None
        n_out, u = int(self.interp.outside.sum()), st.length_scale
        if n_out:  # (into report.json's warnings too, as every logged one)
            log.warning("--targets: %d of %d targets lie outside the mesh (up to %.3g %s, the "
                        "boundary's edges being %.3g %s): each is moved by the field of the "
                        "cell it is least outside of, extrapolated", n_out, k,
                        self.interp.distance_outside.max() / u, st.units,
                        self.interp.edge / u, st.units)
        size, spread_ = body_size(body.input_points), spread(self.targets)
        if k >= 3 and spread_ < self.SMALL_SPAN * size:
            log.warning("--targets: the %d targets spread over %.3g %s (RMS distance to "
                        "their centroid), %.2g of the body's size: if they are to spread over "
                        "the organ, are they in --units (%s)?", k, spread_ / u, st.units,
                        spread_ / size, st.units)

    def add(self, method: str, transform: np.ndarray | None,
            displacement: np.ndarray | None = None) -> None:
        """The targets moved by a displacement (input order, model frame; None: none) and
        then a rigid transform model -> cloud (None: none)."""
        from liverreg.rigid import apply_transform

        x = (self.targets if displacement is None
             else self.interp.positions(np.asarray(displacement, dtype=float)))
        self.positions[method] = x if transform is None else apply_transform(transform, x)

    def errors(self) -> dict[str, np.ndarray]:
        """Method -> target registration error of each target (metres)."""
        from liverreg.targets import tre

        if self.truth is None:
            return {}
        return {m: tre(x, self.truth).errors for m, x in self.positions.items()}

    def report(self) -> dict:
        """report.json's ``targets`` entry (lengths in the run's unit)."""
        from liverreg.targets import TREStats

        s = self.st.length_scale
        out = {"count": len(self.targets), "outside": int(self.interp.outside.sum()),
               "files": self._files(), "truth": bool(self.truth is not None)}
        errors = self.errors()
        if errors:
            out["tre"] = {m: {k: v / s for k, v in TREStats(e).as_dict().items()}
                          for m, e in errors.items()}
        if self.springs is not None:
            out["springs"] = self.springs
        return out

    @staticmethod
    def _file(method: str) -> str:
        return "targets.npy" if method == "optimal-control" else f"targets_{method}.npy"

    def _files(self) -> dict[str, str]:
        """What `write` writes: each method's positions, with the truth the errors and,
        with --png, their picture."""
        out = {m: self._file(m) for m in self.positions if m != "none"}
        if self.truth is not None:
            out["errors"] = "tre.csv"
            if self.st.png:
                out["picture"] = "tre.png"
        return out

    def write(self, d: Path) -> None:
        """The positions (targets*.npy, the run's unit) and, with the truth, tre.csv and,
        with --png, tre.png (rank 0)."""
        from liverreg import results

        s = self.st.length_scale
        for m, x in self.positions.items():
            if m != "none":  # (the targets as given)
                results.save_npy(d / self._file(m), x / s)
        errors = self.errors()
        if not errors:
            return
        names = list(errors)
        table = np.column_stack([np.arange(len(self.targets))] + [errors[m] / s for m in names])
        results.atomic_write(d / "tre.csv", lambda p: np.savetxt(
            p, table, delimiter=",", fmt=["%d"] + ["%.9g"] * len(names), comments="",
            header="target," + ",".join(m.replace("-", "_") for m in names)))
        if self.st.png:
            from liverreg import plots

            # (not the targets left where they were: another scale, drawn, it would
            # squeeze the methods together)
            labels = {self._label(m): e / s for m, e in errors.items() if m != "none"}
            plots.plot_target_errors(d / "tre.png", labels, unit=self.st.units,
                                     title=f"target registration error, {len(self.targets)} "
                                     "targets")

    def _label(self, method: str) -> str:
        if method == "rigid" and self.pose_given:
            return "the pose given alone"
        if method == "springs" and self.springs is not None:
            return f"{TARGET_METHODS[method]} (k {self.springs['stiffness']:.3g} N/m)"
        return TARGET_METHODS[method]

    def print(self) -> None:
        u = self.st.units
        print(f"targets: {len(self.targets)}; their registered positions (the cloud's frame) "
              f"and errors in {' '.join(self._files().values())}")
        errors = self.errors()
        if not errors:
            return
        s = self.st.length_scale
        width = max(len(self._label(m)) for m in errors)
        print(f"  target registration error ({u}):")
        print(f"    {'':<{width}}  " + "".join(f"{h:>10}" for h in ("mean", "std", "median",
                                                                     "max")))
        for m, e in errors.items():
            e = e / s
            print(f"    {self._label(m):<{width}}  " + "".join(
                f"{v:10.4g}" for v in (e.mean(), e.std(), np.median(e), e.max())))


def _spring_baseline(st: Settings, sr, raw: np.ndarray, rigid, noise: float | None):
    """The fictive-spring baseline of `--springs` on the cloud (cloud frame, metres): its
    result and what report.json says of it.

    ``auto`` tunes the stiffness on synthetic cases made like the cloud: its noise level
    (estimated when none was used, ``--noise cv``) and point spacing (`point_spacing`:
    the grid is `spring_grid` at it), misaligned when the pose is fitted (``--rigid
    icp``), else aligned and registered without a pose (a given pose is the cloud's,
    not theirs)."""
    from liverreg import sparse

    k, scores, t0 = st.spring_stiffness, None, time.perf_counter()
    t_tuning, s = 0.0, st.length_scale
    if k == "auto":
        from liverreg import synthetic

        with _context("--springs auto"):
            spacing = sparse.point_spacing(raw)
            if noise is None:
                noise = sparse.estimate_noise(raw)
        fitted = rigid is True  # (the cases' own pose: a given one is this cloud's)
        grid = sparse.spring_grid(sr.material.E, spacing)
        cases = []
        with _context("--springs auto (its synthetic cases)"):
            for j, seed in enumerate(SPRING_TUNING_SEEDS):
                cases.append(synthetic.generate_sparse_case(
                    sr.body, sr.material, seed, coverage=synthetic.COVERAGE_BANDS[j % 3],
                    noise=noise, misalign=fitted, density=1.0 / spacing**2,
                    model=sr.model))
            bar = _progress(len(cases) * len(grid), "--springs auto", st)
            try:
                k, scores = sr.tune_springs(
                    cases, rigid=fitted, grid=grid,
                    callback=None if bar is None else lambda: bar.update(1))
            finally:
                if bar is not None:
                    bar.close()
        log.info("--springs auto: %.3g N/m per point (mean target error per stiffness, %s: "
                 "%s)", k, st.units, {f"{kk:.3g}": round(v / s, 4) for kk, v in scores.items()})
        t_tuning = time.perf_counter() - t0
    with _context("--springs"):
        res = sr.spring_baseline(raw, k, rigid=rigid, max_iterations=sparse.SPRING_UPDATES,
                                 tol=sparse.SPRING_TOL)
    if res.reason != sparse.SPRINGS_CONVERGED:  # (the benchmark's budget: said, kept)
        log.warning("the fictive-spring baseline: %s", res.reason)
    info = {"stiffness": float(k), "tuned": scores is not None,
            "tuning_seeds": list(SPRING_TUNING_SEEDS) if scores is not None else None,
            "tuning_tre": ({f"{kk:.6g}": v / s for kk, v in scores.items()}
                           if scores is not None else None),
            "updates": int(res.iterations), "reason": res.reason, "rms": res.rms / s,
            "time_s": time.perf_counter() - t0 - t_tuning, "tuning_s": t_tuning}
    return res, info


# -- register --------------------------------------------------------------------------
def _progress(total: int, desc: str, st: Settings):
    from mpi4py import MPI

    if st.quiet or st.verbose or MPI.COMM_WORLD.rank != 0:
        return None
    from tqdm import tqdm

    # disable=None: silent when stderr is not a terminal
    return tqdm(total=total, desc=desc, unit="it", leave=False, disable=None, file=sys.stderr)


def cmd_register(args) -> int:
    from mpi4py import MPI

    import liverreg as lr
    from liverreg import results

    st = Settings(args, track=False)
    comm = MPI.COMM_WORLD
    with results.output_dir(st.out, force=st.force,
                            inputs=_input_files(st.inputs().values())) as tmp:
        # (read, then located in the body: a bad file is said before the registration)
        targets = TargetReport(st) if st.__dict__.get("targets") else None
        body, tets, model, control = build_model(st)
        if targets is not None:
            targets.locate(body)
        if st.noise_m is not None:
            return _register_sparse(st, body, tets, model, tmp, targets)
        rigid = resolve_rigid(st, body, st.cloud)
        cloud = read_cloud_model_frame(st.cloud, st, rigid)
        with _context(f"--cloud {st.cloud}", st):
            rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud,
                                                                **st.misfit_options))
        maxiter = st.max_iter or 200
        bar = _progress(maxiter, "register", st)

        def tick(it):
            if bar is not None and it.iteration > 0:
                bar.update(1)
                bar.set_postfix_str(f"misfit {it.objective:.3e}")

        try:
            result = lr.minimize(rf, bounds=st.max_traction, gtol=st.gtol_rel,
                                 maxiter=maxiter, verbose=st.verbose, callback=tick)
        finally:
            if bar is not None:
                bar.close()
        extra = {"rigid": st.rigid_report} if st.rigid_report else {}
        if targets is not None:
            targets.add("none", None)
            if rigid is not None:
                targets.add("rigid", rigid)
            targets.add("optimal-control", rigid, result.displacement)
            extra["targets"] = targets.report()
        petsc_warnings(model, st)
        # every warning of the run: the library's (logged: cloud, material, clamped
        # nodes, bounds, plausibility) and the result's own
        extra["warnings"] = list(dict.fromkeys(collected_warnings() + result.warnings))
        results.save_result(st.out, result, control, cloud=cloud, rigid=rigid, tets=tets,
                            length_scale=st.length_scale, length_unit=st.units,
                            inputs=st.inputs(), extra=extra, directory=tmp,
                            misfit_options=st.misfit_options)
        if st.png:  # (the fields on every rank: a traction's is collective)
            fields = results.result_fields(result, control, rigid, st.length_scale)
            results.on_root(comm, _pictures_register, tmp, body, tets, result, fields, cloud,
                            rigid, st)
        if targets is not None:
            results.on_root(comm, targets.write, tmp)
    if comm.rank == 0:
        rep = results.read_result(st.out)["report"]
        if not st.quiet:
            _print_register(st, body, control, len(cloud), rep)
            if targets is not None:
                targets.print()
        if not result.success:
            said = (result.reason if "not converged" in result.reason
                    else f"not converged ({result.reason})")  # (said once, not nested)
            print(f"liverreg register: warning: {said}; the last iterate is in {st.out}",
                  file=sys.stderr)
    return 0


def _register_sparse(st, body, tets, model, tmp, targets=None) -> int:
    """`register --noise`: rigid, then elastic stopped at the noise (liverreg.sparse), on
    the run's model (its factorisation and PETSc options) with its own control."""
    from mpi4py import MPI

    from liverreg import results
    from liverreg.rigid import apply_transform, invert
    from liverreg.sparse import SparseRegistration

    comm = MPI.COMM_WORLD
    raw = read_cloud_model_frame(st.cloud, st, None)  # the cloud's frame, metres
    spec = str(st.rigid).lower()
    rigid = True if spec == "icp" else False if spec == "none" else read_matrix(
        st.rigid, st.length_scale)
    with _context(f"--cloud {st.cloud}", st):
        # one cloud: direct solves (a precomputed response pays off over many runs, as
        # the cross-validation's six are: 130 times slower on direct solves at 17k nodes)
        sr = SparseRegistration(body, inner_product=st.control, model=model,
                                reduced_operator="auto" if st.noise_m == "cv" else False)
        stop = ({"stop": "cv"} if st.noise_m == "cv" else
                {"noise": None if st.noise_m == "auto" else st.noise_m})
        sp = sr.register(raw, rigid=rigid, bounds=st.max_traction, **stop,
                         **({"maxiter": st.max_iter} if st.max_iter else {}),
                         **st.misfit_options)
    result = sp.registration
    cloud = apply_transform(invert(sp.transform), raw)  # the model's frame
    s = st.length_scale
    extra = {"sparse": {"noise": sp.noise / s if sp.noise is not None else None,
                        "noise_estimated": bool(sp.noise_estimated),
                        "discrepancy": sp.discrepancy / s if sp.discrepancy else None,
                        "rms_history": [r / s for r in sp.rms_history], "reason": sp.reason,
                        "cross_validation": (None if sp.cross_validation is None else
                                             [r / s for r in sp.cross_validation])}}
    if sp.rigid is not None:
        T_icp = np.array(sp.rigid.matrix, dtype=float)
        T_icp[:3, 3] /= s
        # (the rigid stage's own pose: rigid_transform is the one refined with the load)
        extra["rigid"] = {"method": "icp", "rms": sp.rigid.rms / s,
                          "iterations": sp.rigid.iterations,
                          "converged": bool(sp.rigid.converged), "transform": T_icp}
    if targets is not None:
        targets.add("none", None)
        if rigid is not False:  # the rigid stage's own pose (icp), or the one given
            targets.add("rigid", sp.rigid.matrix if sp.rigid is not None else rigid)
    if st.spring_stiffness is not None:
        try:
            springs, info = _spring_baseline(st, sr, raw, rigid, sp.noise)
        except CLIError as e:
            # the registration is done: a baseline that cannot run is left out, said (in
            # serial: under MPI an error may be one rank's, and the others wait for it
            # in a collective call, so it ends the run as any error does)
            if comm.size > 1:
                raise
            log.warning("--springs: the baseline is left out (%s)", e)
            extra["springs"] = {"error": str(e)}
        else:
            extra["springs"] = info
            if targets is not None:
                targets.springs = info
                targets.add("springs", springs.transform, springs.displacement)
    if targets is not None:
        targets.add("optimal-control", sp.transform, sp.displacement)
        extra["targets"] = targets.report()
    petsc_warnings(sr.model, st)
    extra["warnings"] = list(dict.fromkeys(collected_warnings() + result.warnings))
    # (the elastic stage started at the rigid stage's pose, refined with the load since)
    start = None if sp.rigid is None else apply_transform(invert(sp.rigid.matrix), raw)
    results.save_result(st.out, result, sr.control, cloud=cloud, rigid=sp.transform, tets=tets,
                        length_scale=s, length_unit=st.units, inputs=st.inputs(), extra=extra,
                        directory=tmp, misfit_options=st.misfit_options, start_cloud=start)
    if st.png:  # (the fields on every rank: a traction's is collective)
        fields = results.result_fields(result, sr.control, sp.transform, s)
        results.on_root(comm, _pictures_register, tmp, body, tets, result, fields, cloud,
                        sp.transform, st, rms=[r / s for r in sp.rms_history],
                        rms_target=None if sp.discrepancy is None else sp.discrepancy / s)
    if targets is not None:
        results.on_root(comm, targets.write, tmp)
    if comm.rank == 0 and not st.quiet:
        f = results.to_cloud_frame(sp.transform, result.force)  # as report.json has it
        print(f"mesh {st.mesh}: {body.n_input} nodes; cloud {st.cloud}: {len(raw)} points")
        print((f"  noise {sp.noise / s:.3g} {st.units}"
               + (" (estimated)" if sp.noise_estimated else "") + "; " if sp.noise is not None
               else "  ") + f"stop: {sp.reason}")
        print(f"  force [{f[0]:.4g} {f[1]:.4g} {f[2]:.4g}] N, {sp.iterations} iterations, "
              f"{sp.time:.2f} s; results in {st.out}/")
        if "springs" in extra and "error" not in extra["springs"]:
            sk = extra["springs"]
            print(f"  springs: {sk['stiffness']:.3g} N/m per point"
                  + (f" (tuned on 2 synthetic cases of this mesh in {sk['tuning_s']:.1f} s)"
                     if sk["tuned"] else "")
                  + f", {sk['updates']} closest-point updates, RMS distance "
                  f"{sk['rms']:.3g} {st.units}, {sk['time_s']:.2f} s")
        if targets is not None:
            targets.print()
    return 0


def _shown_rest(body, rigid, s):
    """The rest shape as drawn (the rigid pre-alignment's pose, in the output unit), and
    what the colour measures from it: the elastic displacement only."""
    from liverreg import results

    label = "displacement magnitude" if rigid is None else "elastic displacement magnitude"
    return results.apply_transform(rigid, body.input_points) / s, label


def _pictures_register(d, body, tets, result, fields, cloud, rigid, st, rms=None,
                       rms_target=None) -> None:
    from liverreg import plots, results
    from liverreg.zones import boundary_triangles

    s = st.length_scale
    # drawn in the cloud's frame: the rest shape at the rigid pose, so that the colour
    # and the gap to the ghost are the deformation, not the pose
    rest, label = _shown_rest(body, rigid, s)
    shown_cloud = results.apply_transform(rigid, cloud) / s
    f = np.linalg.norm(result.force)
    title = (f"|F| = {f:.3g} N, {result.iterations} iterations"
             + ("" if result.success else ", NOT CONVERGED"))
    plots.plot_registration(d / "registration.png", rest, fields["positions"] - rest,
                            body.zones["matching"].triangles, boundary_triangles(tets)[0],
                            shown_cloud, fields["nodal_forces"], unit=st.units, title=title,
                            colour_label=label)
    plots.plot_convergence(d / "convergence.png", result.history,
                           title=f"stopped: {result.reason}", rms=rms,
                           rms_target=rms_target, unit=st.units)


def _print_register(st, body, control, m, rep) -> None:
    u = st.units
    f = np.array(rep["force"])
    print(f"mesh {st.mesh}: {body.n_input} nodes; {len(control.nodes)} control nodes "
          f"({st.control}); cloud {st.cloud}: {m} points")
    print(f"force [{f[0]:.4g} {f[1]:.4g} {f[2]:.4g}] N, |F| = {rep['force_norm']:.4g} N; "
          f"max {'elastic ' if 'rigid_transform' in rep else ''}displacement "
          f"{rep['max_displacement']:.4g} {u}")
    if "rms_start" in rep:
        rms = f"RMS distance {rep['rms_start']:.4g} -> {rep['rms_end']:.4g} {u}"
        if "rms_fitted_end" in rep:  # (a robust loss: its outliers would hide the fit)
            rms = (f"RMS distance of the points the {st.loss} loss fits "
                   f"{rep['rms_fitted_start']:.4g} -> {rep['rms_fitted_end']:.4g} {u} (of all "
                   f"points {rep['rms_start']:.4g} -> {rep['rms_end']:.4g})")
        print(f"{rms}; {rep['iterations']} iterations, {rep['evaluations']} evaluations, "
              f"{rep['time_s']:.2f} s; stop: {rep['reason']}")
    print(f"wrote {st.out}/: displacement.npy positions.npy nodal_forces.npy report.json "
          "result.xdmf" + (" registration.png convergence.png" if st.png else ""))
    print("  ParaView: open result.xdmf (Xdmf3 reader), Warp By Vector 'displacement'; "
          "Python: numpy.load, json.load, meshio.read")


# -- track -----------------------------------------------------------------------------
def _jsonified(x):
    """x as it reads back from JSON (NaN -> None, arrays -> lists)."""
    import json

    from .results import _jsonable

    return json.loads(json.dumps(_jsonable(x)))


def _float(x) -> float:
    return float("nan") if x is None else float(x)


def cmd_track(args) -> int:
    """Register a sequence; every completed step is kept on disk, --resume continues."""
    from dataclasses import asdict

    from mpi4py import MPI

    import liverreg as lr
    from liverreg import results
    from liverreg.optimize import Iteration

    st = Settings(args, track=True)
    comm = MPI.COMM_WORLD
    truth = read_truth(st.truth) if st.truth else None
    if truth is not None and len(truth) != len(st.clouds):
        raise CLIError(f"--truth {st.truth}: {len(truth)} rows for {len(st.clouds)} clouds")
    out = Path(st.out).absolute()
    partial = results.on_root(comm, results.find_partial, out)
    if st.resume and partial is None and out.exists() and not st.force:
        # complete: of this command only if its inputs are these
        report = out / "report.json"

        def read_inputs():
            if not report.is_file():
                return None
            rep = json.loads(report.read_text())
            return rep.get("inputs") if "steps" in rep else None  # (a register result has none)

        done = results.on_root(comm, read_inputs)
        if done is None:
            raise CLIError(f"--resume: {st.out} is no result of liverreg track (no report.json "
                           "with steps); drop --resume, or give another --out")
        _same_inputs(done, _jsonified(results.describe_inputs(st.inputs())), out)
        if comm.rank == 0 and not st.quiet:
            print(f"--resume: {st.out} is complete (no interrupted run of it); nothing to do")
        if comm.rank == 0 and st.png and not (out / "forces.png").is_file():
            print(f"liverreg track: warning: --png: {st.out} is complete and has no pictures; "
                  "they are drawn by a run (--force runs it again)", file=sys.stderr)
        return 0
    # (an interrupted run's folder that --resume would continue is named by output_dir)
    with results.output_dir(st.out, force=st.force, resume=st.resume,
                            inputs=_input_files(st.inputs().values())) as tmp:
        body, tets, model, control = build_model(st)
        rigid = resolve_rigid(st, body, st.clouds[0])
        clouds = [read_cloud_model_frame(p, st, rigid) for p in st.clouds]
        _check_clouds(st, body, clouds)
        with _context("--clouds"):
            extra = {"maxiter": st.max_iter} if st.max_iter else {}
            tracker = lr.Tracker(model, control, bounds=st.max_traction, gtol=st.gtol_rel,
                                 plausibility=True, scale_start=bool(st.scale_start),
                                 **st.misfit_options, **extra)
        inputs = _jsonified(results.describe_inputs(st.inputs()))
        checkpoint = results.Checkpoint(tmp)
        done = _resume(st, checkpoint, inputs, tracker, clouds[0]) if st.resume else []
        s = st.length_scale
        steps, fields = [], []

        def keep(entry: dict, arrays: dict) -> None:
            steps.append(entry)
            # (a failed step's NaN kept: no rest shape passed off as its answer)
            positions = results.apply_transform(rigid, body.input_points
                                                + arrays["displacement"])
            fields.append({"displacement": (positions - body.input_points) / s,
                           "positions": positions / s,
                           "nodal_forces": results.to_cloud_frame(rigid, arrays["nodal_forces"]),
                           "traction": results.to_cloud_frame(
                               rigid, results.traction_field(control, arrays["control"]))})
            csv.append(entry["step"], np.array(entry["force"], dtype=float),
                       entry["evaluations"], entry["iterations"], _float(entry["time_s"]),
                       _float(entry["misfit"]), entry["converged"])

        csv = results.ForcesCSV(tmp / "forces.csv")  # rewritten from the checkpoint
        for arrays, entry in done:
            keep(entry, arrays)
        bar = _progress(len(clouds) - len(done), "track", st)
        for k in range(len(done), len(clouds)):
            path, cloud = st.clouds[k], clouds[k]
            with _context(f"--clouds {path}", st):
                step = tracker.update(cloud)
            if k == 0:  # what a restart needs, before the first step is on disk
                checkpoint.save_state({"inputs": inputs, **tracker.state()})
            entry = _jsonified({
                # in the clouds' frame, as the positions are (about its origin)
                "step": k, "cloud": str(Path(path).absolute()),
                "force": results.to_cloud_frame(rigid, step.force),
                "moment": results.moment_to_cloud_frame(rigid, step.moment, step.force),
                "misfit": step.misfit, "rms": step.rms / s if step.rms is not None else None,
                "evaluations": step.evaluations, "iterations": step.iterations,
                "newton_iterations": step.newton_iterations,
                "linearisations": step.linearisations, "restart": bool(step.restart),
                "start_scale": step.start_scale,
                "time_s": step.time, "reason": step.reason, "converged": bool(step.converged),
                "failed": bool(step.failed), "error": step.error,
                "warnings": list(dict.fromkeys(step.warnings)),
                "history": [asdict(h) for h in step.history],
                # what the next frame starts from besides the control (the trust radius,
                # a re-based threshold): a resumed run goes on as this one would
                "tracker": {k: v for k, v in tracker.state().items()
                            if k not in ("current", "steps", "setup")}})
            arrays = {"control": step.control, "displacement": step.displacement,
                      "nodal_forces": step.nodal_forces, "current": tracker.current}
            checkpoint.save_step(k, arrays, entry)  # the step is on disk, whole
            keep(entry, arrays)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"|F| {np.linalg.norm(step.force):.3g} N")
            elif st.verbose and comm.rank == 0:
                log.info("step %d: |F| %.4g N, %d iterations, %s", k,
                         np.linalg.norm(step.force), step.iterations, step.reason)
        if bar is not None:
            bar.close()
        petsc_warnings(model, st)
        zones = results.zone_field(body)

        def write() -> None:
            for name in ("displacement", "positions", "nodal_forces"):
                results.save_npy(tmp / f"{name}.npy", np.stack([f[name] for f in fields]))
            series = [{k: v for k, v in f.items() if k != "positions"} for f in fields]
            for f in series:
                f["zones"] = zones
            results.write_series_xdmf(tmp / "result.xdmf", body.input_points / s, tets, series)
            forces = np.array([x["force"] for x in steps], dtype=float)
            warnings = collected_warnings()
            for x in steps:
                warnings += [w for w in x["warnings"] if w not in warnings]
            report = {"steps": [{k: v for k, v in x.items() if k not in ("history", "tracker")}
                                for x in steps],
                      "forces": forces,
                      "failed_steps": [x["step"] for x in steps if x["failed"]],
                      "warnings": warnings,
                      "units": {"length": st.units, "force": "N", "moment": "N m",
                                "traction": "Pa", "misfit": "m^2 (in SI)",
                                "force_error": "N (|f - f_true|)",
                                "relative_force_error": "|f - f_true| / |f_true| (none where "
                                                        "f_true = 0)"},
                      "frame": "model" if rigid is None else "cloud",
                      "inputs": inputs, "versions": results.versions()}
            if rigid is not None:  # the pose every output has composed in
                T = np.array(rigid, dtype=float)
                T[:3, 3] /= s
                report["rigid_transform"] = T
                if st.rigid_report:
                    report["rigid"] = st.rigid_report
            if done:
                report["resumed_at_step"] = len(done)
            if truth is not None:
                err = np.linalg.norm(forces - truth, axis=1)
                report["force_error"] = err
                report["relative_force_error"] = _relative_errors(err, truth)
            results.save_json(tmp / "report.json", report)
            if st.png:
                from liverreg import plots
                from liverreg.zones import boundary_triangles

                last = steps[-1]
                title = (f"{len(steps)} step{'s' if len(steps) != 1 else ''}, "
                         f"{MATERIAL_TITLES[MATERIAL_NAMES[str(st.material).lower()]]}")
                if truth is not None:
                    rel = [e for e in report["relative_force_error"] if e is not None]
                    if rel:
                        title += (f"; error |f - f_true| / |f_true| median {np.median(rel):.1%},"
                                  f" max {np.max(rel):.1%}")
                plots.plot_forces(tmp / "forces.png", forces, truth, title=title)
                # the last step's registration, as register draws one
                f = np.array(last["force"], dtype=float)
                said = f"last step ({last['step']}): |F| = {np.linalg.norm(f):.3g} N" + (
                    f" (true {np.linalg.norm(truth[-1]):.3g} N)" if truth is not None else "")
                said += "" if last["converged"] else ", NOT CONVERGED"
                rest, label = _shown_rest(body, rigid, s)
                plots.plot_registration(
                    tmp / "registration.png", rest, fields[-1]["positions"] - rest,
                    body.zones["matching"].triangles, boundary_triangles(tets)[0],
                    results.apply_transform(rigid, clouds[-1]) / s, fields[-1]["nodal_forces"],
                    unit=st.units, title=said, colour_label=label)
                # a linearised frame's history is its accepted steps, a linearisation each
                plots.plot_convergence(tmp / "convergence.png",
                                       [Iteration(**h) for h in last["history"]],
                                       title=f"last step: {last['reason']}",
                                       xlabel="accepted step (a linearisation each)"
                                       if last.get("linearisations") else "iteration")
        results.on_root(comm, write)
    if comm.rank == 0:  # the result is whole: the checkpoint has done its work
        import shutil

        shutil.rmtree(out / results.CHECKPOINT, ignore_errors=True)
    if comm.rank == 0 and not st.quiet:
        forces = np.array([x["force"] for x in steps], dtype=float)
        print(f"mesh {st.mesh}: {body.n_input} nodes; {len(st.clouds)} clouds; "
              f"{sum(x['converged'] for x in steps)} steps converged"
              + (f" (resumed at step {len(done)})" if done else ""))
        for x in steps[-3:]:
            f = np.array(x["force"], dtype=float)
            print(f"  step {x['step']}: force [{f[0]:.4g} {f[1]:.4g} {f[2]:.4g}] N, "
                  f"{x['iterations']} iterations, {_float(x['time_s']):.2f} s")
        if truth is not None:
            err = np.linalg.norm(forces - truth, axis=1)
            rel = np.array([np.nan if r is None else r for r in _relative_errors(err, truth)])
            done_ = np.isfinite(err)  # (a failed step has no force)
            at_rest = done_ & (np.linalg.norm(truth, axis=1) == 0)
            said = []
            if np.isfinite(rel).any():
                said.append(f"median {np.nanmedian(rel):.1%}, max {np.nanmax(rel):.1%}")
            if at_rest.any():
                said.append(f"{at_rest.sum()} step(s) of zero true force: |f| up to "
                            f"{err[at_rest].max():.3g} N")
            if (~done_).any():
                said.append(f"{(~done_).sum()} failed step(s) left out")
            print("  force error vs truth: " + "; ".join(said))
        print(f"wrote {st.out}/: forces.csv displacement.npy positions.npy nodal_forces.npy "
              "(step, node, xyz) report.json result.xdmf (a time series)"
              + (" forces.png registration.png convergence.png" if st.png else ""))
    failed = [x["step"] for x in steps if x["failed"]]
    if failed and comm.rank == 0:
        print(f"liverreg track: warning: steps {failed} failed (see report.json)",
              file=sys.stderr)
    return 0


def _relative_errors(err: np.ndarray, truth: np.ndarray) -> list[float | None]:
    """|f - f_true| / |f_true| per step; None where the true force is zero (a frame at
    rest: no relative error; its absolute one is in force_error)."""
    norm = np.linalg.norm(truth, axis=1)
    return [None if n == 0 else float(e / n) for e, n in zip(err, norm, strict=True)]


def _check_clouds(st: Settings, body, clouds: list) -> None:
    """Every cloud of a sequence checked against the matching surface at rest before the
    first frame is solved (as each frame's misfit checks its own), so that a bad file
    is said at once, not after the frames before it."""
    check = _rest_cloud_check(body.input_points, body.zones["matching"].triangles)
    for path, cloud in zip(st.clouds, clouds, strict=True):
        with _context(f"--clouds {path}", st):
            check(cloud, path, st.misfit_options["loss"])


def _rest_cloud_check(points: np.ndarray, triangles: np.ndarray):
    """The check each frame's misfit makes of its cloud against the matching surface at
    rest, as a function (cloud, name, loss) raising `CloudError`: its errors only (the
    warnings are each frame's misfit's, said once), the surface's structures built once."""
    from scipy.spatial import cKDTree

    from .checks import body_size, check_cloud, triangle_reach

    nodes = np.unique(triangles)
    ref, local = points[nodes], np.searchsorted(nodes, triangles)
    tree, reach, size = cKDTree(ref), triangle_reach(ref, local), body_size(points)

    def check(cloud: np.ndarray, name: str, loss: str = "l2") -> None:
        check_cloud(cloud, ref, local, points, name=name, tree=tree, reach=reach, size=size,
                    loss=loss, log_warnings=False)
    return check


def _same_inputs(old: dict, new: dict, where, what: str = "") -> None:
    """Refuse to resume a run of other inputs (the scene file's name aside)."""
    old = {k: v for k, v in old.items() if k != "scene"}
    new = {k: v for k, v in new.items() if k != "scene"}
    if old != new:
        differ = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
        raise CLIError(f"--resume: the {what}run in {where} had other inputs "
                       f"({', '.join(differ)} differ); give the same command, or drop "
                       "--resume to start again")


def _resume(st: Settings, checkpoint, inputs: dict, tracker, first_cloud) -> list:
    """The completed steps of an interrupted run, with the tracker put back as it was."""

    state = checkpoint.load_state()
    if state is None:
        return []
    done = checkpoint.load_steps()
    if len(done) > len(st.clouds):  # (fewer clouds would drop completed steps)
        raise CLIError(f"--resume: the interrupted run in {checkpoint.dir.parent} completed "
                       f"{len(done)} steps, and --clouds gives {len(st.clouds)} clouds: give "
                       "at least the clouds of those steps, or drop --resume to start again")
    old, n = state["inputs"], len(done)
    # a completed step depends on its cloud and the ones before it: the later clouds may
    # differ (a bad frame replaced, the sequence extended), and are then the run's; the
    # truth computes nothing; an option a checkpoint predates is as its default was
    before = {**{k: v for k, v in inputs.items() if k not in old and DEFAULTS.get(k) == v},
              **old}
    _same_inputs({k: v for k, v in {**before, "clouds": old.get("clouds", [])[:n]}.items()
                  if k != "truth"},
                 {k: v for k, v in {**inputs, "clouds": inputs.get("clouds", [])[:n]}.items()
                  if k != "truth"}, checkpoint.dir.parent, "interrupted ")
    if old != inputs:
        checkpoint.save_state({**state, "inputs": inputs})
    if not done:
        return []
    # the tracker as after those steps (its functional built on the first cloud): the
    # first step's state, updated by the last step's (steps of earlier releases lack it)
    keys = ("tolerance", "reference", "objective_scale", "first_rms", "radius", "rms0",
            "misfit0", "first_misfit", "setup")
    last = done[-1][1].get("tracker")
    restored = {k: v for k, v in {**state, **(last or {})}.items() if k in keys}
    if last is None:  # (step 0's radius would be stale at step N: afresh, as it was)
        restored.pop("radius", None)
    tracker.restore({**restored, "steps": len(done), "current": done[-1][0]["current"]},
                    first_cloud)
    return done


# -- synth -----------------------------------------------------------------------------
def _check_body_size(points, tets, mesh: str, unit: str, hint: str) -> None:
    """Refuse a body no organ or phantom is, in size: a consistent mislabel (mesh and
    clouds in metres, said to be in mm) passes every other check, and the forces come
    out scaled by the unit's square (synth sampled 1e8 points and ran out of memory)."""
    used = points[np.unique(tets)] if len(tets) and tets.min() >= 0 and tets.max() < len(
        points) else points  # (nodes no tetrahedron uses play no part; bad cells: later)
    if not len(used) or not np.all(np.isfinite(used)):
        return  # (create_body says what is wrong)
    from .checks import body_size, format_length

    size = body_size(used)
    if not BODY_SIZES[0] <= size <= BODY_SIZES[1]:
        raise CLIError(f"--mesh {mesh}: read in {unit}, the body is {format_length(size)} "
                       f"across (an organ or phantom is {format_length(BODY_SIZES[0])} to "
                       f"{format_length(BODY_SIZES[1])}): " + hint)


def _synth_inputs(args):
    """What both kinds of synth read: the mesh (metres), its body with the zones given,
    and the material (collective)."""
    from mpi4py import MPI

    import liverreg as lr
    from liverreg import results

    sparse = args.kind == "sparse"
    wrong = [o for o, v in (("--coverage", args.coverage), ("--misalign", args.misalign or None),
                            ("--loaded", args.loaded)) if v is not None and not sparse]
    wrong += ["--steps"] if sparse and args.steps is not None else []
    if wrong:
        other = "sequence" if sparse else "sparse"
        raise CLIError(f"{', '.join(wrong)}: for synth {other}, not synth {args.kind}")
    if not args.out:
        raise CLIError("give --out DIR, the case folder")
    if not (np.isfinite(args.noise) and args.noise >= 0):
        raise CLIError(f"--noise must be finite and >= 0, got {args.noise}")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    mesh = args.mesh or str(ROOT / "meshes" / "phantom.msh")
    comm = MPI.COMM_WORLD
    try:
        points, tets, groups, tags = results.on_root(comm, lr.read_mesh_file, mesh)
    except lr.MeshError as e:
        raise CLIError(str(e)) from None
    if args.mesh_units is None:  # (the shipped phantom is in metres)
        args.mesh_units = args.units if args.mesh else "m"
    points = points * UNITS[args.mesh_units]
    _check_body_size(points, tets, mesh, args.mesh_units, "is --mesh-units right?")
    need = ("fixed", "loaded", "matching") if sparse else ("fixed", "matching")
    # (selectors in --units, as register and track read them: the printed command's)
    zones = {z: parse_zone(getattr(args, z), f"--{z}", UNITS[args.units]) for z in need}
    said = argparse.Namespace(**{**vars(args), "mesh": mesh})  # (for register's messages)
    try:
        body = lr.create_body(points, tets, groups=groups, group_tags=tags, comm=comm, **zones)
    except lr.ZoneError as e:
        raise CLIError(_zone_message(said, str(e))) from e
    except (ValueError, OSError, RuntimeError) as e:
        raise CLIError(f"--mesh {mesh}: {e}") from e
    missing = [z for z in need if z not in body.zones]
    if missing:  # the generator needs them, named by the mesh's physical groups or given
        raise CLIError(_missing_zones(mesh, missing, groups, f"synth {args.kind} needs " + (
            "fixed, loaded (the hidden face) and matching (the seen face)" if sparse
            else "fixed and matching (the surface the tool pulls on)")))
    _check_zone_facets(said, body, need[1:])
    with _context("--material/--young/--poisson"):
        mat = lr.material(MATERIAL_NAMES[args.material], args.young, args.poisson)
    return mesh, points, tets, body, mat


def _exact(x: float) -> str:
    """A number to repeat on a command line: short, and read back as the same float."""
    short = f"{x:g}"
    return short if float(short) == x else repr(x)


def _zone_flags(args, zones=("fixed", "loaded", "matching")) -> str:
    """The zone options a synth run was given, to repeat in the command it prints."""
    return "".join(f" --{z} {shlex.quote(str(getattr(args, z)))}"
                   for z in zones if getattr(args, z) is not None)


def cmd_synth(args) -> int:
    """A synthetic case: a sparse cloud with targets, or a force sequence."""
    return _synth_sequence(args) if args.kind == "sequence" else _synth_sparse(args)


def _synth_sparse(args) -> int:
    """A synthetic sparse case: cloud, interior targets and their truth, misalignment."""
    from mpi4py import MPI

    from liverreg import results, synthetic

    s = UNITS[args.units]
    lo, hi = parse_floats(args.coverage or "0.28,0.36", 2, "--coverage")
    comm = MPI.COMM_WORLD
    mesh, points, tets, body, mat = _synth_inputs(args)
    with results.output_dir(args.out, force=args.force,
                            inputs=_input_files(vars(args).values())) as tmp:
        with _context("--coverage/--noise"):
            case = synthetic.generate_sparse_case(body, mat, args.seed, coverage=(lo, hi),
                                                  noise=args.noise * s, misalign=args.misalign,
                                                  source=str(Path(mesh).absolute()))
        o = shlex.quote(str(args.out))
        command = (f"liverreg register --mesh {shlex.quote(mesh)} --mesh-units "
                   f"{args.mesh_units}{_zone_flags(args)} --material {args.material} --young "
                   f"{_exact(args.young)} --poisson {_exact(args.poisson)} --cloud "
                   f"{o}/cloud.xyz --units {args.units} --rigid "
                   f"{'icp' if args.misalign else 'none'} --noise auto --targets "
                   f"{o}/targets.npy --targets-true {o}/targets_true.npy --out REG --png")

        def write() -> None:
            case.save(tmp / "case.npz")  # metres, as liverreg.synthetic writes it
            results.atomic_write(tmp / "cloud.xyz", lambda p: np.savetxt(
                p, case.cloud / s, header="x y z", comments=""))
            results.save_npy(tmp / "targets.npy", case.targets / s)
            results.save_npy(tmp / "targets_true.npy", case.targets_true / s)
            T = np.array(case.misalignment, dtype=float)
            T[:3, 3] /= s
            results.atomic_write(tmp / "misalignment.txt", lambda p: np.savetxt(p, T))
            results.save_json(tmp / "case.json", {
                "noise": case.noise / s, "coverage": case.coverage, "units": args.units,
                "points": len(case.cloud), "targets": len(case.targets),
                # what made it, to make it again (as sequence.json says it)
                "seed": args.seed, "coverage_band": [lo, hi], "misalign": bool(args.misalign),
                "mesh": str(Path(mesh).absolute()), "mesh_units": args.mesh_units,
                "mesh_sha256": results.file_hash(mesh),
                "zones": {z: getattr(args, z) or z for z in ("fixed", "loaded", "matching")},
                "material": args.material, "young": args.young, "poisson": args.poisson,
                "register_command": command,
                "metadata_units": "m", "metadata": case.metadata,  # (as generate_... keeps it)
                "versions": results.versions()})
        results.on_root(comm, write)
    if comm.rank == 0 and not args.quiet:
        f = case.metadata.get("resultant_force")
        print(f"mesh {mesh}: case seed {args.seed}, {len(case.cloud)} points on "
              f"{case.coverage:.0%} of the matching surface, {len(case.targets)} targets"
              + (f", force {np.round(f, 4)} N" if f is not None else ""))
        print(f"wrote {args.out}/: cloud.xyz targets.npy targets_true.npy misalignment.txt "
              f"({args.units}) case.json case.npz (metres; liverreg.synthetic.SparseCase.load)")
        print(f"register it: {command}")
    return 0


#: what the frames' node positions of `synth sequence` may take in memory (bytes)
SEQUENCE_MEMORY = 4 * 2**30


def _synth_sequence(args) -> int:
    """A synthetic force sequence: a tool pulls on the matching surface; a cloud and the
    true resultant per frame, the frames' node positions, the tool and the admissible zone
    (the matching nodes near the tool, the zone `track` may load)."""
    from mpi4py import MPI

    from liverreg import results, synthetic
    from liverreg.checks import body_size, deformation_warnings, mean_edge
    from liverreg.forward import ConvergenceError

    s = UNITS[args.units]
    steps = SEQUENCE_STEPS if args.steps is None else args.steps
    if steps < 1:
        raise CLIError(f"--steps must be >= 1, got {steps}")
    comm = MPI.COMM_WORLD
    mesh, points, tets, body, mat = _synth_inputs(args)
    frame = (len(points) + synthetic.SEQUENCE_RECIPE["points"]) * 3 * 8  # bytes
    if steps * frame > SEQUENCE_MEMORY:
        raise CLIError(f"--steps {steps}: the frames' node positions and clouds of this mesh "
                       f"({len(points)} nodes) would take {steps * frame / 2**30:.3g} GiB; at "
                       f"most {SEQUENCE_MEMORY // 2**30} GiB, {SEQUENCE_MEMORY // frame} frames")
    fixed, matching = body.zones["fixed"].nodes, body.zones["matching"].triangles
    # the recipe moves the tool by given lengths; the force that takes scales with E
    recipe = {"max_force": synthetic.SEQUENCE_RECIPE["max_force"] * args.young
              / synthetic.SEQUENCE_YOUNG}
    with results.output_dir(args.out, force=args.force,
                            inputs=_input_files(vars(args).values())) as tmp:
        try:
            sq = synthetic.generate_force_sequence(
                points, tets, fixed, matching, mat, args.seed, steps=steps,
                noise=args.noise * s, recipe=recipe, source=str(Path(mesh).absolute()),
                comm=comm)
        except synthetic.ToolError as e:
            R = synthetic.SEQUENCE_RECIPE
            raise CLIError(
                f"--mesh {mesh}: no tool fits: {e}. The recipe (liverreg.synthetic."
                f"SEQUENCE_RECIPE) is a liver's: a tool of {1e3 * R['tool_radius'][0]:g}-"
                f"{1e3 * R['tool_radius'][1]:g} mm radius over two matching triangles or "
                f"more, {1e3 * R['fixed_clearance']:g} mm from the fixed zone; this body is "
                f"{1e3 * body_size(points):.3g} mm across, its matching triangles' edges "
                f"{1e3 * mean_edge(points, matching):.3g} mm on average") from e
        except (ValueError, ConvergenceError) as e:
            raise CLIError(f"--seed {args.seed}: no sequence drawn with this seed, mesh and "
                           f"material: {e}. Another --seed draws another tool and pull") from e
        # the recipe's pull is a liver's (its lengths in metres): said (logged) when it
        # is too much for this body or material, as track would say it of its estimate
        u = sq.positions - points[None]
        worst = int(np.argmax(np.max(np.linalg.norm(u, axis=2), axis=1)))
        lo, hi = synthetic.SEQUENCE_RECIPE["tool_displacement"]
        warnings = [f"frame {worst}: {w}" for w in deformation_warnings(
            points, tets, u[worst], mat.is_linear,
            hint=f"the recipe moves the tool {1e3 * lo:g}-{1e3 * hi:g} mm, a liver's "
            "(liverreg.synthetic.SEQUENCE_RECIPE; generate_force_sequence takes another "
            "recipe)")]
        # a cloud track would refuse (pulled beyond its check of a cloud of this body at
        # rest) is no sequence to write: said here, as track would say it
        from liverreg.pointcloud import CloudError

        check = _rest_cloud_check(points, matching)
        for k, c in enumerate(sq.clouds):
            try:
                check(c, f"frame {k}'s cloud")
            except CloudError as e:
                lo, hi = synthetic.SEQUENCE_RECIPE["tool_displacement"]
                why = str(e).split("; align it first")[0]  # (synth's clouds are aligned)
                raise CLIError(
                    f"--mesh {mesh}: track would refuse this sequence: {why}. The recipe "
                    f"(liverreg.synthetic.SEQUENCE_RECIPE) moves the tool {1e3 * lo:g}-"
                    f"{1e3 * hi:g} mm, a liver's, which may be too much for this body "
                    f"({1e3 * body_size(points):.3g} mm across), or --noise "
                    f"{args.noise:g} {args.units} too much for it; "
                    "generate_force_sequence takes another recipe") from None
        R = sq.metadata["recipe"]
        adm_radius = R["admissible"] * sq.tool_radius
        admissible = synthetic.admissible_nodes(points, matching, sq.tool_centre, adm_radius)
        width = max(2, len(str(steps - 1)))
        o = shlex.quote(str(args.out))
        command = (f"liverreg track --mesh {shlex.quote(mesh)} --mesh-units {args.mesh_units}"
                   f"{_zone_flags(args, ('fixed', 'matching'))} --loaded {o}/admissible.npy "
                   f"--material {args.material} --young {_exact(args.young)} --poisson "
                   f"{_exact(args.poisson)} --clouds {o}/pointclouds/pc*.txt --units {args.units} "
                   f"--truth {o}/true-forces.npy --out TRACK --png")

        def write() -> None:
            (tmp / "pointclouds").mkdir(exist_ok=True)
            for k, c in enumerate(sq.clouds):
                results.atomic_write(tmp / "pointclouds" / f"pc{k:0{width}d}.txt",
                                     lambda p, c=c: np.savetxt(p, c / s))
            results.save_npy(tmp / "true-forces.npy", sq.forces)
            results.save_npy(tmp / "positions.npy", sq.positions / s)
            results.save_npy(tmp / "tool-nodes.npy", np.asarray(sq.tool_nodes, np.int64))
            results.save_npy(tmp / "admissible.npy", np.asarray(admissible, np.int64))
            results.save_json(tmp / "sequence.json", {
                "units": args.units, "steps": steps, "noise": args.noise,
                "points_per_cloud": int(sq.clouds.shape[1]),
                "tool_centre": (np.asarray(sq.tool_centre) / s).tolist(),
                "tool_radius": sq.tool_radius / s, "admissible_radius": adm_radius / s,
                "admissible_nodes": len(admissible),
                "peak_displacement": sq.metadata["peak_displacement"] / s,
                "mesh": str(Path(mesh).absolute()), "mesh_units": args.mesh_units,
                "zones": {z: getattr(args, z) or z for z in ("fixed", "matching")},
                "material": args.material, "young": args.young, "poisson": args.poisson,
                "track_command": command, "warnings": warnings,
                "metadata_units": "m", "metadata": sq.metadata,  # (as generate_... keeps it)
                "versions": results.versions()})
        results.on_root(comm, write)
    if comm.rank == 0 and not args.quiet:
        t = sq.metadata["trajectory"]
        path = ("let go at the end" if t["release"]
                else f"its size x{t['growth']:.2f} by the last frame")
        print(f"mesh {mesh}: sequence seed {args.seed}, {steps} frames of "
              f"{sq.clouds.shape[1]} points; a tool of {len(sq.tool_nodes)} nodes pulls "
              f"{t['first_force_N']:.3g} N at {t['angle_to_normal_deg']:.0f} deg to the normal, "
              f"turning {t['turn_deg']:.0f} deg, {path}; peak displacement "
              f"{sq.metadata['peak_displacement'] / s:.3g} {args.units}")
        print(f"wrote {args.out}/: pointclouds/pc*.txt positions.npy ({args.units}) "
              "true-forces.npy (N, the frames' resultants) tool-nodes.npy admissible.npy "
              "(node indices of the mesh) sequence.json")
        print(f"track it: {command}")
    return 0


# -- mesh ------------------------------------------------------------------------------
def _mesh_script(name: str):
    import importlib.util

    path = ROOT / "meshes" / f"{name}.py"
    if not path.is_file():
        raise CLIError(f"the gmsh scripts are in the source tree's meshes/ folder; {path} is "
                       "not there (install liverreg from its source tree)")
    spec = importlib.util.spec_from_file_location(f"_liverreg_meshes_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def cmd_mesh(args) -> int:
    from mpi4py import MPI

    out = Path(args.out).absolute()
    if out.exists() and not args.force:
        raise CLIError(f"{out} exists; use --force to replace it")
    if out.suffix != ".msh":
        raise CLIError(f"--out {args.out}: gmsh writes .msh files")
    if args.size is not None and not (np.isfinite(args.size) and args.size > 0):
        raise CLIError(f"--size must be finite and > 0, got {args.size}")
    sizes = {"box": ("lx", "ly", "lz"), "cap": ("radius",)}.get(args.kind, ())
    for name in sizes:
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            raise CLIError(f"--{name} must be finite and > 0, got {v}")
    if args.kind == "cap" and not (np.isfinite(args.cut_height)
                                   and abs(args.cut_height) < args.radius):
        raise CLIError(f"--cut-height must be inside the ball (|h| < --radius "
                       f"{args.radius}), got {args.cut_height}")
    if MPI.COMM_WORLD.rank != 0:
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".msh", dir=out.parent)
    os.close(fd)
    try:
        if args.kind == "phantom":
            mod = _mesh_script("phantom")
            mod.build_phantom(args.size or mod.DEFAULT_SIZE, output=tmp)
        elif args.kind == "box":
            _mesh_script("box").build_box(args.lx, args.ly, args.lz, args.size or 0.125, tmp)
        else:
            _mesh_script("sphere_cap").build_sphere_cap(args.radius, args.cut_height,
                                                        args.size or 0.012, tmp)
        from liverreg.results import _usual_mode

        _usual_mode(tmp)  # (a temporary file's 0600 would stay)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    if not args.quiet:
        import liverreg as lr

        points, tets, groups, _ = lr.read_mesh_file(out)
        print(f"wrote {out}: {len(points)} nodes, {len(tets)} tetrahedra, groups "
              + ", ".join(f"{k} ({len(v)} triangles)" for k, v in groups.items()))
    return 0


# -- demo ------------------------------------------------------------------------------
def cmd_demo(args) -> int:
    names = args.names or list(DEFAULT_DEMOS)
    from mpi4py import MPI

    if MPI.COMM_WORLD.size > 1:  # (each rank would start the demos as children of its own)
        raise CLIError("demo runs the demos one after another in child processes: not "
                       "under mpirun; run a demo's script with mpirun instead (mpirun -n 2 "
                       "python demos/force_estimation.py OUT)")
    unknown = [n for n in names if n not in DEMOS]
    if unknown:
        raise CLIError(f"unknown demo {', '.join(unknown)}; choose from {', '.join(DEMOS)}")
    if not args.names:  # the default set: say so when a demo is not in this tree
        for n in [n for n in names if not (ROOT / "demos" / DEMOS[n]).is_file()]:
            print(f"== demo {n}: demos/{DEMOS[n]} is not in this source tree, skipped")
            names.remove(n)
        if not names:
            raise CLIError(f"no demo to run: {ROOT / 'demos'} is missing (the demos live in "
                           "the source tree; run them from a clone of the repository)")
    out = Path(args.out).absolute()
    failed = []
    for name in names:
        script = ROOT / "demos" / DEMOS[name]
        if not script.is_file():
            raise CLIError(f"demo {name}: {script} not found (demos live in the source tree)")
        cmd = [sys.executable, str(script), str(out / name)] + (["--quick"] if args.quick else [])
        t0 = time.perf_counter()
        print(f"== demo {name}: {script.name} -> {out / name}", flush=True)
        proc = subprocess.run(cmd, capture_output=args.quiet, text=True)
        took = time.perf_counter() - t0
        if proc.returncode != 0:
            failed.append(name)
            if args.quiet:
                sys.stderr.write(proc.stderr[-2000:])
        print(f"== demo {name}: {'done' if proc.returncode == 0 else 'FAILED'} in {took:.0f} s",
              flush=True)
    if failed:
        raise CLIError(f"demo {', '.join(failed)} failed (output above)")
    print(f"pictures and ParaView files (.xdmf: Xdmf3 reader) are in {out}/")
    return 0


# -- entry point -----------------------------------------------------------------------
COMMANDS = {"register": cmd_register, "track": cmd_track, "synth": cmd_synth,
            "mesh": cmd_mesh, "demo": cmd_demo}


class _Warnings(logging.Handler):
    """Collects the warnings of the ``liverreg`` loggers during a command, for report.json."""

    def __init__(self):
        super().__init__(level=logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        msg = record.getMessage()
        if msg not in self.messages:
            self.messages.append(msg)


class _Once(logging.Filter):
    """Print a warning once on stderr: a sequence repeats them every step, with other
    figures (the steps' own lists in report.json keep each)."""

    # (numbers, not the digits of a name: pc01.txt and pc02.txt are other files)
    _FIGURES = re.compile(r"(?<![\w./-])[-+]?\d+(\.\d+)?(e[-+]?\d+)?%?(?![\w/])")

    def __init__(self):
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record):
        if record.levelno < logging.WARNING:
            return True
        kind = self._FIGURES.sub("#", record.getMessage())
        if kind in self.seen:
            return False
        self.seen.add(kind)
        return True


_collector: _Warnings | None = None


def collected_warnings() -> list[str]:
    """The warnings logged so far by this command (each once, in order)."""
    return list(_collector.messages) if _collector is not None else []


def _setup_logging(verbose: bool, quiet: bool = False) -> None:
    from mpi4py import MPI

    import liverreg as lr

    level = logging.INFO if verbose else logging.WARNING
    if MPI.COMM_WORLD.rank != 0:
        level = logging.ERROR
    logging.basicConfig(level=level, format="%(name)s: %(message)s", stream=sys.stderr,
                        force=True)
    logging.getLogger("liverreg").setLevel(level)
    for h in logging.getLogger().handlers:
        h.addFilter(_Once())
        if quiet and not verbose:  # nothing on stderr but errors; the warnings are
            h.setLevel(logging.ERROR)  # still collected, into report.json
    lr.show_jit_log(verbose)


class Terminated(KeyboardInterrupt):
    """SIGTERM (a scheduler's or timeout's stop), taken as Ctrl-C is: what was written
    is cleaned up, or kept for --resume."""


def _terminate(signum, frame) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 on success)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return _main(argv)
    before = signal.signal(signal.SIGTERM, _terminate)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, before)


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    command = "liverreg"
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.version:
            from . import __version__

            print(f"liverreg {__version__}")
            return 0
        if not args.command:
            parser.print_help()
            return 2
        command = f"liverreg {args.command}"
        _setup_logging(bool(getattr(args, "verbose", False)), bool(getattr(args, "quiet", False)))
        global _collector
        _collector = _Warnings()
        logging.getLogger("liverreg").addHandler(_collector)
        try:
            return COMMANDS[args.command](args)
        finally:
            logging.getLogger("liverreg").removeHandler(_collector)
            _collector = None
    except KeyboardInterrupt as e:
        terminated = isinstance(e, Terminated)
        print(f"{command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    except SystemExit as e:  # --help
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    except Exception as e:  # noqa: BLE001 - the one line a user reads
        if debug:
            import traceback

            traceback.print_exc()
        _print_error(command, e)
        return 1 if isinstance(e, (CLIError, ValueError, OSError)) else 3


def _print_error(command: str, e: Exception) -> None:
    try:
        from mpi4py import MPI

        if MPI.COMM_WORLD.rank != 0:
            return
    except ImportError:  # pragma: no cover
        pass
    msg = " ".join(str(e).split()) or type(e).__name__
    if not isinstance(e, (CLIError, ValueError, OSError)):
        msg = f"{type(e).__name__}: {msg} (rerun with --debug for the traceback)"
    print(f"{command}: error: {msg}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
