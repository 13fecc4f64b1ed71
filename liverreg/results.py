"""Saving results: NumPy arrays, a JSON report and ParaView files, in the input node order.

A result folder holds

* ``displacement.npy`` (n, 3): positions minus reference coordinates, the rigid
  part (when there is one) composed in; ``positions.npy`` (n, 3) the registered
  node positions; ``nodal_forces.npy`` (n, 3) the estimated nodal loads (N);
* ``report.json``: resultant force and moment, misfit and RMS distance at the start
  and end, counts, time, stop reason, rigid transform, inputs with their SHA-256,
  versions and units;
* ``result.xdmf`` + ``result.h5``: the mesh with displacement, nodal forces,
  traction and zone fields, written by meshio (ParaView: open ``result.xdmf`` with
  the "Xdmf3 Reader (T)"; "Warp By Vector" by ``displacement`` shows the registered
  organ; ``meshio.read`` gives the arrays back in input order);
* for a sequence, ``forces.csv`` (one row a step, appended and flushed as each
  step ends) and arrays with a leading step axis. While it runs, each completed
  step is also kept whole in the partial folder (`Checkpoint`), from which an
  interrupted run resumes; the checkpoint is removed once the result is complete.

Every array is in the node order of the input mesh file. Lengths are written in
the unit the user chose (``length_scale`` is metres per unit); forces stay in N,
moments in N m and tractions in Pa.

A folder is written atomically: into a hidden sibling ``.NAME.partial-*`` first,
renamed to NAME at the end, so a failed run leaves no half-written result and an
existing folder is only replaced when asked (``force=True``). Rank 0 writes
(`on_root`: its error is raised on every rank, so none waits for it).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
from mpi4py import MPI

from . import __version__
from ._mpi import on_root
from .mesh import ZONE_BITS, Body

#: columns of forces.csv
FORCE_COLUMNS = ("step", "fx", "fy", "fz", "norm", "evaluations", "iterations", "time_s",
                 "misfit", "converged")


class OutputExistsError(FileExistsError):
    """The output folder exists and replacing it was not asked for."""


# -- the folder ------------------------------------------------------------------------
@contextlib.contextmanager
def output_dir(path: str | os.PathLike, force: bool = False,
               comm: MPI.Comm = MPI.COMM_WORLD, resume: bool = False,
               inputs: Iterable[str | os.PathLike] = ()) -> Iterator[Path]:
    """Write a result folder atomically: yields a temporary folder, renamed to ``path``.

    On an exception the temporary folder is removed and ``path`` is left as it
    was; but a temporary folder holding completed steps (a non-empty `CHECKPOINT`
    subfolder) is kept, named on stderr, so that finished steps are never lost
    (on KeyboardInterrupt too). Collective: every rank gets the same temporary
    path, rank 0 does the file system work.

    Args:
        resume: continue in the newest partial folder of ``path`` that holds a
            checkpoint (`find_partial`), if there is one; else start a new one.
        inputs: the files the run reads: ``force`` never replaces a folder that
            holds one of them.

    Raises:
        OutputExistsError: ``path`` exists (and is not an empty folder) and
            ``force`` is False; or ``force`` would replace a folder that is not a
            result folder (no `RESULT_MARKERS` file), that holds an input, or that
            holds the working folder. Checked before anything is written.
    """
    path = Path(path).absolute()

    def make() -> str:
        old = find_partial(path) if resume else None
        # completed steps of runs that did not finish (kill -9, a crash: nothing could
        # clean up), which this run will not use: said, not deleted
        left = sorted(str(p) for p in path.parent.glob(f".{path.name}.partial-*")
                      if p != old and _has_checkpoint(p))
        if left:
            logging.getLogger("liverreg").warning(
                "%s: %d unfinished run(s) of this folder left completed steps in %s (killed, "
                "or still running?): %s; remove them once not needed", path, len(left),
                ", ".join(left), "this run resumes a newer one" if old is not None else
                "--resume continues the newest")
        # the result goes in path's place at the end, resumed or not: what is there
        # is replaced only as a new run would replace it
        empty = path.is_dir() and not any(path.iterdir())
        if path.exists() and not force and not empty:
            raise OutputExistsError(f"{path} exists; replace it with --force "
                                    "(force=True in Python)")
        if path.exists() and not path.is_dir():
            raise OutputExistsError(f"{path} exists and is not a folder")
        if path.exists() and not empty:
            _check_replaceable(path, inputs)
        if old is not None:
            return str(old)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent)
        _usual_mode(tmp, directory=True)
        return tmp

    def clean_up(e: BaseException) -> None:
        kept = _has_checkpoint(tmp)
        if not kept:
            shutil.rmtree(tmp, ignore_errors=True)
        elif isinstance(e, KeyboardInterrupt):
            print(f"interrupted: the completed steps are in {tmp} (--resume continues)",
                  file=sys.stderr, flush=True)
        else:
            print(f"the completed steps are kept in {tmp} (--resume continues)",
                  file=sys.stderr, flush=True)

    def rename() -> None:
        old = None
        occupied = path.exists() and not (path.is_dir() and not any(path.iterdir()))
        if occupied and not force:
            # another run wrote it meanwhile: not replaced without force (nothing lost)
            raise OutputExistsError(f"{path} was written by another run meanwhile; this "
                                    f"run's result is in {tmp} (rename it, or run again "
                                    "with --force)")
        if occupied:
            try:  # (again: it may have appeared meanwhile)
                _check_replaceable(path, inputs)
            except OutputExistsError as e:
                raise OutputExistsError(f"{e} (it appeared meanwhile; this run's result is "
                                        f"in {tmp})") from None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.replace(path, old / "x")  # move aside; then the new one in its place
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    tmp = Path(on_root(comm, make))
    try:
        yield tmp
    except BaseException as e:
        # (not collective: a rank's error need not be every rank's)
        if comm.rank == 0:
            clean_up(e)
        raise
    comm.barrier()  # every rank's part written (a collective writer's too)
    on_root(comm, rename)


#: the subfolder of a partial result folder that holds the completed steps of a sequence
CHECKPOINT = "checkpoint"
#: a folder holding one of these is a result folder, which ``force`` may replace
RESULT_MARKERS = ("report.json", "case.json", "sequence.json")


def _check_replaceable(path: Path, inputs) -> None:
    """Refuse to replace (``force``) anything but a result folder that holds neither an
    input of the run nor the working folder: its whole content goes."""
    real = path.resolve()
    here = Path.cwd().resolve()
    if here == real or real in here.parents:
        raise OutputExistsError(f"{path} holds the working folder: it is never replaced; "
                                "give another output folder")
    for f in inputs:
        if real in Path(f).resolve().parents:
            raise OutputExistsError(f"{path} holds an input of this run ({f}): it is never "
                                    "replaced; give another output folder")
    if not any((path / m).is_file() for m in RESULT_MARKERS):
        raise OutputExistsError(f"{path} is not a liverreg result folder (no "
                                f"{' or '.join(RESULT_MARKERS)}): --force replaces only "
                                "those; give another output folder")


def _has_checkpoint(d: Path) -> bool:
    c = d / CHECKPOINT
    return c.is_dir() and any(c.glob("step-*.npz"))


def find_partial(path: str | os.PathLike) -> Path | None:
    """The newest partial folder of ``path`` (``.NAME.partial-*``) with completed steps."""
    path = Path(path).absolute()
    found = [p for p in path.parent.glob(f".{path.name}.partial-*") if _has_checkpoint(p)]
    return max(found, key=lambda p: (p / CHECKPOINT).stat().st_mtime) if found else None


def durable_write(path: str | os.PathLike, write) -> Path:
    """`atomic_write`, with the data and the rename flushed to disk (fsync)."""
    path = Path(path)

    def flushed(tmp):
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    atomic_write(path, flushed)
    with contextlib.suppress(OSError):  # the rename itself: fsync the folder
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _usual_mode(path, directory: bool = False) -> None:
    """The permissions a plain open or mkdir would give (the temporary names' are 0600
    and 0700, which a rename keeps: results no one else on the machine could read)."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def atomic_write(path: str | os.PathLike, write) -> Path:
    """Write one file through ``write(tmp_path)`` to a temporary name, then rename it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        _usual_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    return path


def save_npy(path, array) -> Path:
    """np.save, atomically (to a temporary name, then renamed)."""
    def write(tmp):
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(array))
    return atomic_write(path, write)


def save_json(path, data) -> Path:
    """JSON with NumPy values turned into lists, atomically."""
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(_jsonable(data), f, indent=2)
            f.write("\n")
    return atomic_write(path, write)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not np.isfinite(x):
        return None  # JSON has no inf/nan
    if isinstance(x, Path):
        return str(x)
    return x


def file_hash(path: str | os.PathLike) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def describe_inputs(inputs: dict) -> dict:
    """Inputs as given, with the SHA-256 of those that are files."""
    out = {}
    for k, v in inputs.items():
        if isinstance(v, (list, tuple)) and v and all(isinstance(p, (str, Path)) for p in v) \
                and all(os.path.isfile(p) for p in v):
            out[k] = [{"path": str(Path(p).absolute()), "sha256": file_hash(p)} for p in v]
        elif isinstance(v, (str, Path)) and os.path.isfile(v):
            out[k] = {"path": str(Path(v).absolute()), "sha256": file_hash(v)}
        else:
            out[k] = v if isinstance(v, (str, int, float, bool, type(None), list, dict)) \
                else repr(v)
    return out


def versions() -> dict:
    """Versions of liverreg and the stack under it."""
    out = {"liverreg": __version__, "python": platform.python_version()}
    with contextlib.suppress(Exception):
        import dolfinx

        out["dolfinx"] = dolfinx.__version__
    with contextlib.suppress(Exception):
        from petsc4py import PETSc

        out["petsc"] = ".".join(map(str, PETSc.Sys.getVersion()))
    out["numpy"] = np.__version__
    with contextlib.suppress(Exception):
        import scipy

        out["scipy"] = scipy.__version__
    return out


# -- geometry --------------------------------------------------------------------------
def zone_field(body: Body) -> np.ndarray:
    """Per input node, the bit mask of the zones it is in (`liverreg.mesh.ZONE_BITS`)."""
    out = np.zeros(body.n_input, dtype=np.int32)
    for name, zone in body.zones.items():
        out[zone.nodes] |= ZONE_BITS[name]
    return out


def rms_distance(points: np.ndarray, cloud: np.ndarray, triangles: np.ndarray) -> float:
    """RMS distance (points' unit) of a cloud to a triangulated surface over ``points``."""
    return float(np.sqrt(np.mean(surface_distances(points, cloud, triangles) ** 2)))


def surface_distances(points: np.ndarray, cloud: np.ndarray, triangles: np.ndarray
                      ) -> np.ndarray:
    """Each cloud point's distance (points' unit) to a triangulated surface over ``points``."""
    import igl

    nodes = np.unique(triangles)
    tri = np.searchsorted(nodes, triangles).astype(np.int64)
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(cloud, float),
                                               np.ascontiguousarray(points[nodes], float), tri)
    return np.sqrt(d2)


def apply_transform(T: np.ndarray | None, x: np.ndarray) -> np.ndarray:
    """x -> R x + t for a 4x4 homogeneous transform (identity when None)."""
    from .rigid import apply_transform as rigid_apply

    return x if T is None else rigid_apply(np.asarray(T, dtype=float), x)


def traction_field(control, c: np.ndarray) -> np.ndarray:
    """The P1 traction (Pa) of an ``l2`` (or ``h1``: the same traction, another inner
    product) control per input node, zero off the zone; for a ``nodal`` control, the
    nodal forces divided by the lumped area of each node."""
    out = np.zeros((control.body.n_input, 3))
    c = np.asarray(c, dtype=float).reshape(-1, 3)
    if control.inner_product in ("l2", "h1"):
        out[control.nodes] = c
        return out
    # nodal: the lumped boundary mass of the loaded zone turns N into Pa where defined
    from .control import Control

    area = Control(control.body, "l2") if len(control.body.zones["loaded"].triangles) else None
    if area is None:
        return out
    w = area.weights.reshape(-1, 3)[:, 0]
    lumped = np.zeros(control.body.n_input)
    lumped[area.nodes] = w
    nodes = control.nodes
    ok = lumped[nodes] > 0
    out[nodes[ok]] = c[ok] / lumped[nodes[ok], None]
    return out


def write_mesh_xdmf(path: str | os.PathLike, points: np.ndarray, tets: np.ndarray,
                    point_data: dict[str, np.ndarray]) -> Path:
    """One mesh with point fields as XDMF + HDF5 (meshio), in the given node order."""
    import meshio

    path = Path(path)
    data = {k: np.ascontiguousarray(np.nan_to_num(np.asarray(v))) for k, v in point_data.items()}
    meshio.write(path, meshio.Mesh(np.asarray(points, float), [("tetra", np.asarray(tets))],
                                   point_data=data))
    return path


def write_series_xdmf(path: str | os.PathLike, points: np.ndarray, tets: np.ndarray,
                      steps: Sequence[dict[str, np.ndarray]],
                      times: Sequence[float] | None = None) -> Path:
    """A time series (one set of point fields a step) as XDMF + HDF5 (meshio)."""
    import meshio

    path = Path(path).absolute()
    times = list(range(len(steps))) if times is None else list(times)
    # meshio's TimeSeriesWriter puts the .h5 in the working directory
    with contextlib.chdir(path.parent), meshio.xdmf.TimeSeriesWriter(path.name) as w:
        w.write_points_cells(np.asarray(points, float), [("tetra", np.asarray(tets))])
        for t, fields in zip(times, steps, strict=True):
            w.write_data(float(t), point_data={
                k: np.ascontiguousarray(np.nan_to_num(np.asarray(v))) for k, v in fields.items()})
    return path


# -- one registration ------------------------------------------------------------------
def to_cloud_frame(rigid: np.ndarray | None, vectors) -> np.ndarray:
    """Vectors (..., 3) of the model's frame (forces, tractions) in the cloud's: turned
    by the rotation of the model-to-cloud ``rigid``; as they are without one."""
    v = np.asarray(vectors, dtype=float)
    return v if rigid is None else v @ np.asarray(rigid, dtype=float)[:3, :3].T


def moment_to_cloud_frame(rigid: np.ndarray | None, moment, force) -> np.ndarray:
    """A moment about the model frame's origin (of the resultant ``force``) as the
    moment about the cloud frame's origin: R m + t x R f for ``rigid`` = (R, t)."""
    m = np.asarray(moment, dtype=float)
    if rigid is None:
        return m
    T = np.asarray(rigid, dtype=float)
    return T[:3, :3] @ m + np.cross(T[:3, 3], T[:3, :3] @ np.asarray(force, dtype=float))


def registration_report(result, control, cloud: np.ndarray | None = None,
                        rigid: np.ndarray | None = None, length_scale: float = 1.0,
                        length_unit: str = "m", inputs: dict | None = None,
                        extra: dict | None = None, misfit_options: dict | None = None,
                        start_cloud: np.ndarray | None = None) -> dict:
    """The content of report.json for a `RegistrationResult` (lengths in the user's unit).

    Args:
        cloud: the registered cloud in the model's frame (metres), for the RMS.
        misfit_options: the misfit's ``loss``, ``trim``, ``delta`` (metres): with a
            robust loss, the RMS distance of the points it fits is reported too
            (``rms_fitted_start``, ``rms_fitted_end``), beside that of all points.
        start_cloud: the cloud in the model's frame at the elastic stage's start, when
            not ``cloud`` (a pose refined with the load started at the rigid stage's).
        rigid: the 4x4 model-to-cloud transform composed into every output: positions,
            force, moment (about the cloud frame's origin) and tractions are in the
            cloud's frame; ``elastic_displacement`` stays in the model's.
        length_scale: metres per output unit (1e-3 for mm).
    """
    body = control.body
    s = 1.0 / length_scale
    force = to_cloud_frame(rigid, result.force)
    report = {
        "force": force, "force_norm": float(np.linalg.norm(result.force)),
        "moment": moment_to_cloud_frame(rigid, control.moment(result.control), result.force),
        "frame": "model" if rigid is None else "cloud (elastic_displacement: model)",
        "misfit_start": result.history[0].objective if result.history else None,
        "misfit_end": result.misfit, "objective_end": result.objective,
        "iterations": result.iterations, "evaluations": result.evaluations,
        "time_s": result.time, "reason": result.reason, "success": bool(result.success),
        # (the elastic part: with a rigid transform, displacement.npy has it composed in)
        "max_displacement": float(np.nanmax(np.linalg.norm(result.displacement, axis=1))) * s,
        "control": {"kind": control.inner_product, "nodes": int(len(control.nodes))},
    }
    if cloud is not None and "matching" in body.zones:
        tris = body.zones["matching"].triangles
        report["points"] = int(len(cloud))
        d0 = surface_distances(body.input_points, cloud if start_cloud is None else
                               start_cloud, tris)
        d1 = surface_distances(body.input_points + np.nan_to_num(result.displacement), cloud,
                               tris)
        report["rms_start"] = float(np.sqrt(np.mean(d0**2))) * s
        report["rms_end"] = float(np.sqrt(np.mean(d1**2))) * s
        options = dict(misfit_options or {})
        if options.get("loss", "l2") != "l2":
            # what the loss fits, which a robust loss's outliers would hide in the RMS
            from .misfit import fit_rms

            report["rms_fitted_start"] = fit_rms(d0, **options) * s
            report["rms_fitted_end"] = fit_rms(d1, **options) * s
    if rigid is not None:
        T = np.array(rigid, dtype=float)
        T[:3, 3] *= s
        report["rigid_transform"] = T
    report["units"] = {"length": length_unit, "force": "N", "moment": "N m",
                       "traction": "Pa", "misfit": "m^2 (misfit and objective, in SI)",
                       "max_displacement": f"{length_unit} (elastic)"}
    report["history"] = [{"iteration": h.iteration, "objective": h.objective,
                          "gradient_norm": h.gradient_norm, "evaluations": h.evaluations,
                          "time_s": h.time} for h in result.history]
    report.update(extra or {})
    if inputs is not None:
        report["inputs"] = describe_inputs(inputs)
    report["versions"] = versions()
    report["written"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return report


def result_fields(result, control, rigid: np.ndarray | None = None,
                  length_scale: float = 1.0) -> dict[str, np.ndarray]:
    """The per-node arrays of a result, input order, lengths in the user's unit."""
    body = control.body
    X = body.input_points
    u = np.asarray(result.displacement, dtype=float)
    positions = apply_transform(rigid, X + u)
    return {
        "displacement": (positions - X) / length_scale,
        "positions": positions / length_scale,
        "elastic_displacement": u / length_scale,
        "nodal_forces": to_cloud_frame(rigid, result.nodal_forces),
        "traction": to_cloud_frame(rigid, traction_field(control, result.control)),
    }


def save_result(out: str | os.PathLike, result, control, *, cloud=None, rigid=None,
                tets: np.ndarray | None = None, length_scale: float = 1.0,
                length_unit: str = "m", inputs: dict | None = None, extra: dict | None = None,
                force: bool = False, directory: Path | None = None,
                misfit_options: dict | None = None, start_cloud=None) -> Path:
    """Save a `RegistrationResult` to a folder (see the module doc for the files).

    Args:
        out: the folder; replaced only when ``force`` (atomically, see `output_dir`).
        result: what `liverreg.minimize` returned.
        control: the `Control` of the registration (for the moment and traction).
        cloud: the cloud registered (model frame, metres), for the RMS distance.
        rigid: 4x4 model-to-cloud transform (metres), composed into the positions.
        tets: the input tetrahedra (c, 4), else gathered from the mesh.
        length_scale, length_unit: metres per output length unit, and its name.
        inputs: name -> value (files get their SHA-256) recorded in the report.
        extra: more report entries.
        directory: write into this existing folder instead (no atomic rename;
            the CLI uses it inside its own `output_dir`).
        misfit_options, start_cloud: see `registration_report`.

    Returns:
        The folder. Collective (every rank calls it; rank 0 writes).
    """
    missing = [a for a in ("objective", "history", "control", "displacement") if not hasattr(
        result, a)]
    if missing:
        raise TypeError(f"save_result writes a RegistrationResult (minimize's, a "
                        f"SparseResult's registration); a {type(result).__name__} has no "
                        f"{', '.join(missing)} (a tracked sequence is written by liverreg track)")
    body = control.body
    f = np.asarray(result.force, dtype=float)
    mine = control.resultant(result.control)  # (checked there)
    if not np.allclose(mine, f, rtol=1e-6, atol=1e-9 * max(float(np.abs(f).max()), 1e-30)):
        # another control of the same size would write its traction and moment
        raise ValueError(f"control is not this result's: the {control.inner_product} "
                         f"control's resultant of its control vector is {mine}, the result's "
                         f"force {f}")
    if tets is None:
        tets = body.input_cells
    fields = result_fields(result, control, rigid, length_scale)
    report = registration_report(result, control, cloud, rigid, length_scale, length_unit,
                                 inputs, extra, misfit_options, start_cloud)
    if directory is not None:
        _write_result_files(Path(directory), body, tets, fields, report, length_scale)
        return Path(directory)
    with output_dir(out, force=force, comm=body.comm) as tmp:
        _write_result_files(tmp, body, tets, fields, report, length_scale)
    return Path(out)


def _write_result_files(d: Path, body: Body, tets, fields, report, length_scale) -> None:
    zones = zone_field(body)

    def write():
        for name in ("displacement", "positions", "nodal_forces"):
            save_npy(d / f"{name}.npy", fields[name])
        data = dict(fields)
        data.pop("positions")
        data["zones"] = zones
        write_mesh_xdmf(d / "result.xdmf", body.input_points / length_scale, tets, data)
        save_json(d / "report.json", report)
    on_root(body.comm, write)


# -- a sequence ------------------------------------------------------------------------
class ForcesCSV:
    """forces.csv of a sequence: one row a step, appended and flushed as it ends.

    Collective (rank 0 writes, `on_root`)."""

    def __init__(self, path: str | os.PathLike, comm: MPI.Comm = MPI.COMM_WORLD):
        self.path, self.comm = Path(path), comm
        on_root(comm, self._write, "w", FORCE_COLUMNS)

    def append(self, step: int, force, evaluations: int, iterations: int, time_s: float,
               misfit: float, converged: bool) -> None:
        force = np.asarray(force, dtype=float)
        on_root(self.comm, self._write, "a", [
            step, *(f"{v:.10g}" for v in force), f"{np.linalg.norm(force):.10g}",
            evaluations, iterations, f"{time_s:.4f}", f"{misfit:.10g}", int(bool(converged))])

    def _write(self, mode: str, row) -> None:
        with open(self.path, mode, newline="") as f:
            csv.writer(f).writerow(row)
            f.flush()
            os.fsync(f.fileno())


class Checkpoint:
    """The completed steps of a sequence in a partial result folder, to resume from.

    ``CHECKPOINT/state.json`` holds what a restart needs besides the steps (the
    inputs and `Tracker.state`: the sequence threshold, objective scale and the rest);
    ``CHECKPOINT/step-NNNNN.npz`` one step each: its arrays and its report entry
    (JSON). Each file is written to a temporary name, flushed to disk and renamed:
    a step is on disk whole or not at all. Rank 0 writes; loading is collective.
    """

    def __init__(self, folder: str | os.PathLike, comm: MPI.Comm = MPI.COMM_WORLD):
        self.dir, self.comm = Path(folder) / CHECKPOINT, comm
        on_root(comm, self.dir.mkdir, exist_ok=True)

    def save_state(self, state: dict) -> None:
        on_root(self.comm, durable_write, self.dir / "state.json", lambda p: Path(p).write_text(
            json.dumps(_jsonable(state), indent=1) + "\n"))

    def load_state(self) -> dict | None:
        def load():
            f = self.dir / "state.json"
            return json.loads(f.read_text()) if f.exists() else None
        return on_root(self.comm, load)

    def save_step(self, k: int, arrays: dict[str, np.ndarray], info: dict) -> None:
        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, info=np.array(json.dumps(_jsonable(info))),
                         **{k: np.asarray(v) for k, v in arrays.items()})
        on_root(self.comm, durable_write, self.dir / f"step-{k:05d}.npz", write)

    def load_steps(self) -> list[tuple[dict[str, np.ndarray], dict]]:
        """The completed steps 0, 1, ... (up to the first missing one)."""
        def load():
            out = []
            while (self.dir / f"step-{len(out):05d}.npz").exists():
                with np.load(self.dir / f"step-{len(out):05d}.npz") as z:
                    arrays = {k: z[k] for k in z.files if k != "info"}
                    out.append((arrays, json.loads(str(z["info"]))))
            return out
        return on_root(self.comm, load)


def read_forces_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """forces.csv back as columns (arrays)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in FORCE_COLUMNS}


def read_result(directory: str | os.PathLike) -> dict:
    """A result folder back: its arrays and its report."""
    d = Path(directory)
    out = {name: np.load(d / f"{name}.npy") for name in ("displacement", "positions",
                                                          "nodal_forces")
           if (d / f"{name}.npy").exists()}
    out["report"] = json.loads((d / "report.json").read_text())
    return out


__all__ = ["CHECKPOINT", "FORCE_COLUMNS", "Checkpoint", "ForcesCSV", "OutputExistsError",
           "atomic_write", "durable_write", "file_hash", "find_partial", "output_dir",
           "read_forces_csv", "read_result", "registration_report",
           "result_fields", "save_json", "save_npy", "save_result", "write_mesh_xdmf",
           "write_series_xdmf"]
