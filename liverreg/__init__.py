"""liverreg: elastic registration of an organ model onto a point cloud, and force estimation.

The pipeline, one module per stage: `mesh` and `zones` (the body), `materials`,
`forward` (the direct model and its adjoint), `control`, `misfit`, `reduced`
(the reduced functional) and `optimize` (L-BFGS-B); above the core, `tracking`
(a force over a sequence of clouds) and `rigid`, `sparse`, `synthetic`, `targets`
(sparse-data registration); `checks` says what to doubt, `pointcloud` reads clouds,
`results` saves what a registration found. The command line (`liverreg.cli`) is a
face over these, which they never import.
"""

import logging as _logging

__version__ = "0.1.0"

# ffcx calls logging.basicConfig() when dolfinx imports it: a root handler that
# would make a user's later logging.basicConfig(level=...) a silent no-op
_root_handlers_before = list(_logging.getLogger().handlers)

from .control import Control, Regularisation, SobolevControl  # noqa: E402
from .forward import ConvergenceError, ForwardModel, LinearSolveError  # noqa: E402
from .materials import (  # noqa: E402
    LinearElastic,
    Material,
    NeoHookean,
    SaintVenantKirchhoff,
    material,
)
from .mesh import Body, MeshError, create_body, load_mesh, read_mesh_file  # noqa: E402
from .misfit import LinearSurface, Misfit, load_points  # noqa: E402
from .optimize import Iteration, RegistrationResult, control_bounds, minimize  # noqa: E402
from .pointcloud import CloudError, read_cloud  # noqa: E402
from .reduced import ReducedFunctional  # noqa: E402
from .results import read_result, save_result  # noqa: E402
from .rigid import RigidResult, icp  # noqa: E402 - the sparse-data layer, above the core
from .sparse import SparseRegistration, SparseResult, estimate_noise, view_zones  # noqa: E402
from .surrogate import LinearisedFunctional  # noqa: E402 - the tracker's linearisations
from .synthetic import (  # noqa: E402
    ForceSequence,
    SparseCase,
    generate_force_sequence,
    generate_sparse_case,
)
from .targets import TargetInterpolator, TREStats, tre  # noqa: E402
from .tracking import Tracker, TrackingError, TrackingStep, track  # noqa: E402
from .zones import Ball, Box, NormalCone, ZoneError  # noqa: E402


class _RankZero(_logging.Filter):
    """Under MPI, the library's warnings and notes are rank 0's: every rank computes
    them alike, and a script run with mpirun printed each once per rank (errors pass).
    A script that runs independent serial bodies (COMM_SELF) on each rank sees rank 0's
    only: it can remove this filter from the ``liverreg`` loggers."""

    def filter(self, record):
        from mpi4py import MPI

        return record.levelno >= _logging.ERROR or MPI.COMM_WORLD.rank == 0


for _name in ("liverreg", "liverreg.mesh", "liverreg.sparse"):
    _logging.getLogger(_name).addFilter(_RankZero())


def _is_build_chatter(record: _logging.LogRecord) -> bool:
    # the JIT compiles forms with setuptools' distutils, which logs every compiler
    # command at INFO on the root logger (and sets the root level to INFO)
    path = record.pathname.replace("\\", "/")
    return record.levelno < _logging.WARNING and ("/distutils/" in path or "/setuptools/" in path)


class _HideBuildChatter(_logging.Filter):
    show = False

    def filter(self, record):
        return self.show or not _is_build_chatter(record)


_jit_filter = _HideBuildChatter()


def show_jit_log(show: bool = True) -> None:
    """Let the JIT compiler's command lines through the root logger (hidden by default)."""
    _jit_filter.show = bool(show)


def _tidy_logging() -> None:
    root = _logging.getLogger()
    for h in list(root.handlers):
        if h not in _root_handlers_before:
            root.removeHandler(h)
    if _jit_filter not in root.filters:
        root.addFilter(_jit_filter)


_tidy_logging()

__all__ = [
    "Ball", "Body", "Box", "CloudError", "Control", "ConvergenceError", "ForwardModel",
    "Iteration", "LinearElastic", "LinearSolveError", "LinearSurface", "LinearisedFunctional",
    "Material", "MeshError",
    "Misfit",
    "NeoHookean", "NormalCone", "ReducedFunctional", "RegistrationResult", "Regularisation",
    "SaintVenantKirchhoff", "SobolevControl", "ForceSequence", "generate_force_sequence",
    "Tracker", "TrackingError", "TrackingStep", "ZoneError",
    "control_bounds",
    "create_body", "load_mesh", "load_points", "material", "minimize", "read_cloud",
    "read_mesh_file", "read_result", "save_result", "show_jit_log", "track",
    "RigidResult", "SparseCase", "SparseRegistration", "SparseResult", "TREStats",
    "TargetInterpolator", "estimate_noise", "generate_sparse_case", "icp", "tre", "view_zones",
]
