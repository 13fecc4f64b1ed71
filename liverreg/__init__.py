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
__version__ = "0.1.0"
