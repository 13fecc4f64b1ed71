"""Plausibility checks: what a careful user would look at before trusting a registration.

Errors are for inputs that cannot give a meaningful answer (a cloud in millimetres
against a mesh in metres, a cloud far from the organ, too few points); warnings,
returned as sentences and logged on the ``liverreg`` logger, for answers that may
be right but deserve a look (active bounds, huge displacements or strains,
inverted elements).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from .pointcloud import CloudError

log = logging.getLogger("liverreg")

#: a cloud whose extent differs from the matching surface's by more than this
#: factor is in other units (1000 for millimetres against metres)
SCALE_MISMATCH = 20.0
#: a cloud whose median distance to the matching surface exceeds this fraction of
#: the body's size is not of this organ, or not aligned with it
FAR_CLOUD = 0.5
#: a cloud with a point this many body sizes from the surface is none of it (beyond any
#: units mismatch, which SCALE_MISMATCH tells; 1e300 read from a file, a binary file)
FAR_COORDINATES = 1e6
#: a point farther than this many body sizes from its cloud's middle (the coordinate-wise
#: median: inside the organ's bounding box when most points are on it) is on no part of
#: the organ, however deformed or moved
STRAY = 2.0
#: after a fit, a point farther from the surface than this many times the noise the
#: residuals show (their median over that of |N(0, 1)|) and than a triangle's edge is
#: an outlier: Gaussian noise puts one point in 1.7 million there
OUTLIER_SCALES = 5.0
#: the median of |z| for z ~ N(0, 1): a point-to-surface distance's median under noise
HALF_NORMAL_MEDIAN = 0.6745
#: beyond this share of the points off the surface, a fit that failed (or a cloud of
#: something else), not outliers: the trimmed loss's default trim (10 %) and more
OUTLIER_SHARE = 0.25
#: displacements beyond this fraction of the body's size are implausible
LARGE_DISPLACEMENT = 0.25
#: principal strains beyond this are outside small-strain (linear) elasticity
LINEAR_STRAIN_LIMIT = 0.1
#: and beyond this, doubtful for any model of soft tissue here
STRAIN_LIMIT = 0.5
#: strains are warned about when this share of the volume exceeds the limit
STRAINED_SHARE = 0.01


def body_size(points: np.ndarray) -> float:
    """Diagonal of the axis-aligned bounding box (m)."""
    points = np.asarray(points, dtype=float)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def spread(points: np.ndarray) -> float:
    """RMS distance of points to their centroid (m; unchanged by a rigid motion, as a
    bounding box's diagonal is not)."""
    points = np.asarray(points, dtype=float)
    if not len(points):
        return 0.0
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))


def format_length(x: float) -> str:
    """A length (m) for a message: in millimetres below a metre (an organ's scale, and the
    unit the sparse pipeline reports in), else in metres; either way with its unit, so
    it reads the same whatever unit the inputs were given in."""
    x = float(x)
    mm = f"{x * 1e3:.3g}"
    return f"{mm} mm" if abs(float(mm)) < 1e3 else f"{x:.3g} m"  # (0.9996 m: "1 m")


def mean_edge(points: np.ndarray, triangles: np.ndarray) -> float:
    """Mean length of the triangles' edges (m; an edge shared by two counts twice)."""
    t = points[triangles]
    return float(np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2).mean())


def triangle_reach(points: np.ndarray, triangles: np.ndarray) -> float:
    """How far a point of a triangle can be from the triangle's centroid, at most (m)."""
    t = points[triangles]
    return float(np.max(np.linalg.norm(t - t.mean(axis=1)[:, None], axis=2)))


#: approximation allowed in the far-cloud test's neighbour search (a bound either way)
_EPS = 1.0


def _distinct(points: np.ndarray) -> np.ndarray:
    """The distinct rows of points (sorted), by one lexicographic sort."""
    if len(points) == 0:
        return points
    s = points[np.lexsort(points.T[::-1])]
    keep = np.ones(len(s), dtype=bool)
    keep[1:] = np.any(s[1:] != s[:-1], axis=1)
    return s[keep]


def check_cloud(cloud: np.ndarray, surface_points: np.ndarray, triangles: np.ndarray,
                body_points: np.ndarray, name: str = "the point cloud",
                tree: cKDTree | None = None, reach: float | None = None,
                size: float | None = None, weights: np.ndarray | None = None,
                loss: str = "l2", log_warnings: bool = True) -> list[str]:
    """Refuse a cloud that cannot be registered onto the surface; return warnings.

    Args:
        cloud: (m, 3) points.
        surface_points, triangles: the matching surface (in the cloud's frame).
        body_points: the body's nodes, for its size.
        name: how to call the cloud in messages (e.g. its file name).
        tree: a cKDTree of ``surface_points`` if one is at hand.
        reach: the largest distance of a triangle's point to its nearest node bound
            (computed when None).
        size: `body_size` of ``body_points`` if known.
        weights: the points' weights (zero-weight points are not checked).
        loss: the misfit's loss: points that cannot be on the organ are refused for
            ``"l2"``, which they would pull on; a robust loss is only warned of them.
        log_warnings: log the warnings too (a check ahead of the misfit's own: not).

    Raises:
        CloudError: fewer than 3 distinct points, units off by a large factor, points
            on no part of the organ (`STRAY`; with the l2 loss), or a cloud far from
            the surface.
    """
    cloud = np.asarray(cloud, dtype=float)
    if weights is not None:
        cloud = cloud[np.asarray(weights) > 0]
    distinct = _distinct(cloud)
    if len(distinct) < 3:
        raise CloudError(f"{name} has {len(distinct)} distinct point(s)"
                         + (" of positive weight" if weights is not None else "")
                         + ": at least 3 are needed to register anything")
    warnings = []
    if len(distinct) < len(cloud):
        warnings.append(f"{name} has {len(cloud) - len(distinct)} duplicated points "
                        "(kept: they weigh twice)")
    used = np.flatnonzero(np.bincount(np.ravel(triangles), minlength=len(surface_points)))
    surf = surface_points[used]
    size = body_size(body_points) if size is None else size
    # coordinates no organ's frame has (1e300, a binary file read as numbers): said as
    # such, not as a units mismatch (nor with an overflow warning before it)
    reach_out = float(np.max(np.abs(distinct - surf.mean(axis=0))))
    if not reach_out <= FAR_COORDINATES * size:
        raise CloudError(f"{name} has coordinates up to {format_length(reach_out)} from the "
                         f"surface's centre, on a body of {format_length(size)}: no cloud of "
                         "this body")
    # a few points on no part of the organ (a camera's background, a stray reflection):
    # said as such, not as a units mismatch (the spread test below would read them so)
    if len(distinct) >= 3:
        r = np.linalg.norm(cloud - np.median(distinct, axis=0), axis=1)
        stray = r > STRAY * size
        if stray.any() and stray.mean() < 0.5:
            what = (f"{name}: {int(stray.sum())} of {len(cloud)} points lie more than "
                    f"{STRAY:g} body sizes ({format_length(STRAY * size)}) from the cloud's "
                    f"middle (the farthest {format_length(r.max())}): they are on no part of "
                    "the organ")
            if loss == "l2":
                raise CloudError(f"{what}; remove them, or use a robust loss (loss="
                                 "'trimmed' or 'huber'; --loss on the command line)")
            warnings.append(f"{what}; the {loss} loss weighs them less, which may not be "
                            "enough: removing them is safer")
            cloud = cloud[~stray]
            distinct = _distinct(cloud)
    extent, surf_extent = spread(distinct), spread(surf)
    ratio = extent / surf_extent if surf_extent > 0 else np.inf
    # a partial cloud is smaller than the surface (a tool's patch, a tenth of it or
    # less), never much larger: only a far smaller one means other units
    if not (1 / SCALE_MISMATCH**2 <= ratio <= SCALE_MISMATCH):
        guess = ""
        if 300 <= ratio <= 3000:
            guess = (" (is it in millimetres while the mesh is in metres? say so: "
                     "read_cloud(path, scale=1e-3), or --units mm with --mesh-units m)")
        elif 1 / 3000 <= ratio <= 1 / 300:
            guess = " (is it in metres while the mesh is in millimetres?)"
        raise CloudError(f"{name} is {ratio:.3g} times the size of the matching surface"
                         f"{guess}: the units do not agree")
    # a lower bound of each point's distance to the surface, cheap enough for every
    # frame: to the nearest surface node, less the largest triangle's reach (the
    # k-d tree's approximate neighbour is within (1 + eps) of the nearest)
    tree = cKDTree(surface_points) if tree is None else tree
    d, _ = tree.query(cloud, eps=_EPS)
    d = d / (1.0 + _EPS)
    if reach is None:
        reach = triangle_reach(surface_points, triangles)
    median = float(np.median(np.maximum(d - reach, 0.0)))
    if median > FAR_CLOUD * size:
        raise CloudError(f"{name} is far from the matching surface: median distance over "
                         f"{format_length(median)} on a body of {format_length(size)}; align "
                         "it first (a rigid pre-alignment or a transform)")
    for w in warnings if log_warnings else []:
        log.warning(w)
    return warnings


def deformation_warnings(points: np.ndarray, tets: np.ndarray, displacement: np.ndarray,
                         linear: bool, hint: str = "check the cloud's units, its alignment "
                         "and the bounds") -> list[str]:
    """Warnings on a displacement field (input order) of a tetrahedral body.

    Args:
        points, tets: the body's nodes and tetrahedra (input order).
        displacement: (n, 3) nodal displacement.
        linear: whether the model is small-strain (linear elasticity).
        hint: what to check when the displacement is large for the body (by default
            about an estimate's inputs).
    """
    u = np.asarray(displacement, dtype=float)
    out = []
    if not np.all(np.isfinite(u)):
        return ["the displacement has non-finite values"]
    size = body_size(points)
    umax = float(np.max(np.linalg.norm(u, axis=1)))
    if umax > LARGE_DISPLACEMENT * size:
        out.append(f"the largest displacement, {format_length(umax)}, is {umax / size:.0%} of "
                   f"the body's size ({format_length(size)}): implausible for an organ; {hint}")
    # deformation gradient per cell: F = I + (du) (dX)^-1 with edge matrices
    X = points[tets]
    dX = (X[:, 1:] - X[:, :1]).transpose(0, 2, 1)
    du = (u[tets][:, 1:] - u[tets][:, :1]).transpose(0, 2, 1)
    G = du @ np.linalg.inv(dX)
    F = np.eye(3) + G
    J = np.linalg.det(F)
    inverted = int(np.count_nonzero(J <= 0))
    if inverted:
        out.append(f"{inverted} of {len(tets)} tetrahedra are inverted (det F <= 0) in the "
                   "deformed state: the answer is not physical")
    if linear:
        strain = 0.5 * (G + G.transpose(0, 2, 1))
        limit, what = LINEAR_STRAIN_LIMIT, "small-strain (linear) elasticity"
    else:
        strain = 0.5 * (F.transpose(0, 2, 1) @ F - np.eye(3))
        limit, what = STRAIN_LIMIT, "the model"
    # by volume: a point load always strains its few cells hard, which says nothing
    # about the model's validity; a part of the body beyond the limit does
    e = np.max(np.abs(np.linalg.eigvalsh(strain)), axis=1)
    vol = np.abs(np.linalg.det(dX))
    share = float(vol[e > limit].sum() / vol.sum())
    if share > STRAINED_SHARE:
        out.append(f"{share:.0%} of the body's volume has a principal strain beyond what "
                   f"{what} describes well (about {limit:g}; largest {e.max():.2g})")
    for w in out:
        log.warning(w)
    return out


def outlier_warnings(distances: np.ndarray, edge: float, loss: str = "l2",
                     weights: np.ndarray | None = None) -> list[str]:
    """A warning when a few points stay far off the fitted surface.

    Such points (a tool, a stray reflection, another organ in view) pull a least-squares
    fit toward them. A point is counted when it is farther than `OUTLIER_SCALES` times
    the noise level the residuals show (their median over `HALF_NORMAL_MEDIAN`) and
    farther than ``edge``. More than `OUTLIER_SHARE` of the points so far are not said
    to be outliers (to remove) but a fit that did not explain them.

    Args:
        distances: each point's distance to the registered surface (m).
        edge: a length below which no point is called an outlier (the matching
            triangles' mean edge: the model's own facets are not the data's outliers).
        loss: the misfit's loss; only ``"l2"`` is warned about (a robust loss
            discounts such points already).
        weights: the points' weights (zero-weight points are not counted).
    """
    d = np.asarray(distances, dtype=float)
    if weights is not None:
        d = d[np.asarray(weights) > 0]
    if loss != "l2" or len(d) < 3:
        return []
    median = float(np.median(d))
    cut = max(OUTLIER_SCALES * median / HALF_NORMAL_MEDIAN, edge)
    k = int(np.count_nonzero(d > cut))
    if not k:
        return []
    w = (f"{k} of {len(d)} points are farther than {format_length(cut)} from the registered "
         f"surface (the farthest {format_length(d.max())}; the median {format_length(median)}): ")
    if k > OUTLIER_SHARE * len(d):
        w += (f"over {OUTLIER_SHARE:.0%} of them, so rather a fit that did not explain "
              "part of the cloud than outliers: check the zones (is the loaded zone where "
              "the load acts?), the bounds and the cloud")
    else:
        w += ("outliers (not the organ's surface) pull a least-squares fit toward them; "
              "remove them, or use a robust loss (loss='trimmed' or 'huber'; --loss on the "
              "command line)")
    log.warning(w)
    return [w]


def bound_warnings(z: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list[str]:
    """A warning when bounds hold the optimiser back (at a bound, gradient pushing out)."""
    at = ((z <= lo) & (g > 0)) | ((z >= hi) & (g < 0))  # descent (-g) points out
    at &= np.isfinite(lo) | np.isfinite(hi)
    at &= lo < hi  # (a component fixed, e.g. by a zero zone weight, is no limit)
    k = int(np.count_nonzero(at))
    if not k:
        return []
    w = (f"bounds are active on {k} of {len(z)} control components: the admissible set "
         "limits the answer (with a maximal intensity, the force may be underestimated)")
    log.warning(w)
    return [w]


def _petsc_library():
    """The PETSc shared library this process uses (loaded by petsc4py), or None."""
    import ctypes

    from petsc4py import PETSc  # noqa: F401 - loads the library

    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "libpetsc" in ln and ".so" in ln})
    except OSError:
        return None
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
            if hasattr(lib, "PetscOptionsUsed"):
                return lib
        except OSError:
            continue
    return None


def unused_petsc_options(prefix: str, names) -> list[str] | None:
    """The options among ``names`` (without prefix or dash) that PETSc never queried.

    PETSc's own notion (``PetscOptionsUsed``, what ``-options_left`` prints at exit):
    an option set but never read by any object is misspelt or not for this solver.
    Ask after the objects have been set up and used (some are read at the first solve).

    Returns:
        Option names as the user wrote them (``-name``), or None when the PETSc
        library cannot be asked (then nothing is said).
    """
    import ctypes

    lib = _petsc_library()
    if lib is None:
        return None
    out = []
    for name in names:
        used = ctypes.c_int(0)
        if lib.PetscOptionsUsed(None, (prefix + name).encode(), ctypes.byref(used)) != 0:
            return None
        if not used.value:
            out.append("-" + name)
    return out


__all__ = ["CloudError", "body_size", "bound_warnings", "check_cloud", "deformation_warnings",
           "outlier_warnings", "unused_petsc_options"]
