"""liverreg: elastic registration of an organ model onto a point cloud, and force estimation.

The pipeline, one module per stage: `mesh` and `zones` (the body), `materials`,
`forward` (the direct model and its adjoint), `control`, `misfit`, `reduced`
(the reduced functional) and `optimize` (L-BFGS-B); above the core, `tracking`
(a force over a sequence of clouds).
"""

from .control import Control, Regularisation
from .forward import ConvergenceError, ForwardModel, LinearSolveError
from .materials import LinearElastic, Material, NeoHookean, SaintVenantKirchhoff, material
from .mesh import Body, MeshError, create_body, load_mesh, read_mesh_file
from .misfit import Misfit, load_points
from .optimize import Iteration, RegistrationResult, control_bounds, minimize
from .reduced import ReducedFunctional
from .tracking import Tracker, TrackingStep, track
from .zones import Ball, Box, NormalCone, ZoneError

__all__ = [
    "Ball", "Body", "Box", "Control", "ConvergenceError", "ForwardModel", "Iteration",
    "LinearElastic", "LinearSolveError", "Material", "MeshError", "Misfit", "NeoHookean",
    "NormalCone", "ReducedFunctional", "RegistrationResult", "Regularisation",
    "SaintVenantKirchhoff", "Tracker", "TrackingStep", "ZoneError", "control_bounds",
    "create_body", "load_mesh", "load_points", "material", "minimize", "read_mesh_file", "track",
]
from .rigid import RigidResult, icp  # noqa: E402 - the sparse-data layer, above the core
from .sparse import SparseRegistration, SparseResult, estimate_noise, view_zones  # noqa: E402
from .synthetic import SparseCase, generate_sparse_case  # noqa: E402
from .targets import TargetInterpolator, TREStats, tre  # noqa: E402

__all__ += [
    "RigidResult", "SparseCase", "SparseRegistration", "SparseResult", "TREStats",
    "TargetInterpolator", "estimate_noise", "generate_sparse_case", "icp", "tre", "view_zones",
]
__version__ = "0.1.0"
