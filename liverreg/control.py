"""The control: the load allowed on the loaded zone, and its regularisation.

The control vector ``c`` holds 3 values per control node, in the order of
`Control.nodes` (input node indices) then x, y, z. Two parametrisations:

* ``l2``: ``c`` is a P1 traction (Pa) on the loaded facets; the nodal load is
  ``B c`` with B the boundary mass matrix, and the control nodes are the nodes of
  the loaded triangles. Its inner product is the L2(loaded surface) one.
* ``nodal`` (the paper's): ``c`` is the nodal forces (N) themselves on the nodes
  of the loaded zone, with the Euclidean inner product.

Both span the same loads on the loaded triangles' nodes, so they share the optimum.
L-BFGS-B only knows the Euclidean inner product: it is given the variable
``z = sqrt(w) * c`` with ``w`` the lumped boundary mass (``l2``) or ones
(``nodal``), which makes its steps those of the (lumped) L2 inner product, so
that the iteration count does not grow with mesh refinement, and keeps bounds
on ``c`` simple bounds on ``z``.

Every array here is the same on all ranks except the owned-load arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import ufl
from dolfinx.fem import petsc as fem_petsc

from . import _compat
from .checks import mean_edge
from .mesh import Body

INNER_PRODUCTS = ("l2", "nodal")
#: the controls `make_control` builds: those two and ``h1`` (`SobolevControl`)
CONTROLS = (*INNER_PRODUCTS, "h1")

log = logging.getLogger("liverreg")


@dataclass(frozen=True)
class Regularisation:
    """R(c) = alpha/2 ||b||^2 + beta/2 |b|_{H1(loaded surface)}^2, zero by default.

    ``||b||`` is the norm of the control's inner product (L2 of the traction, or
    Euclidean of the nodal forces); the seminorm is that of the P1 field whose
    nodal values are ``c``, with the tangential (surface) gradient.
    """

    alpha: float = 0.0
    beta: float = 0.0

    def __post_init__(self):
        for k in ("alpha", "beta"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"regularisation weight {k} must be finite and >= 0, got {v}")


def node_vector(a: np.ndarray, n_nodes: int) -> np.ndarray | None:
    """A per-node array flattened, when its layout cannot be misread: 1-D, a row, a
    column, or (n_nodes, 3), a row per node; None for a (3, k) block (it has the count
    but would be read component-major) or more dimensions."""
    if a.ndim <= 1 or (a.ndim == 2 and (1 in a.shape or a.shape == (n_nodes, 3))):
        return a.ravel()
    return None


def as_point(point, refusal: str = "a point must be 3 finite coordinates") -> np.ndarray:
    """A point as 3 coordinates (a copy; a row or column taken), or a ValueError:
    ``refusal`` and the shape given."""
    p = np.array(point, dtype=float)
    if p.size != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"{refusal}, got shape {p.shape}")
    return p.reshape(3)


class Control:
    """The admissible load on the loaded zone of a body.

    Args:
        body: the body; needs a ``loaded`` zone.
        inner_product: ``"l2"`` (traction) or ``"nodal"`` (nodal forces).
    """

    #: whether bounds on c are simple bounds on the optimiser's variable
    takes_bounds = True

    def __init__(self, body: Body, inner_product: str = "l2"):
        if inner_product not in INNER_PRODUCTS:
            raise ValueError(f"inner_product must be one of {INNER_PRODUCTS}, "
                             f"got {inner_product!r}")
        if "loaded" not in body.zones:
            raise ValueError("the body has no loaded zone: there is nothing to control")
        zone = body.zones["loaded"]
        if inner_product == "l2" and len(zone.triangles) == 0:
            raise ValueError("the loaded zone has no boundary triangle to carry a traction; "
                             "use inner_product='nodal' for a set of isolated nodes")
        self.body, self.inner_product = body, inner_product
        self.nodes = np.unique(zone.triangles) if inner_product == "l2" else zone.nodes
        fixed = (np.isin(self.nodes, body.zones["fixed"].nodes) if "fixed" in body.zones
                 else np.zeros(len(self.nodes), dtype=bool))
        if fixed.all():
            raise ValueError("every node of the loaded zone is in the fixed zone: "
                             "no load there can move the body")
        #: control nodes (input indices) inside the fixed zone: their load is
        #: taken by the support and moves nothing
        self.clamped = self.nodes[fixed]
        # a traction zone next to the support shares its border nodes with it, as it
        # should; what deserves a word is load put where only the support feels it
        if inner_product == "l2" and "fixed" in body.zones:
            inside = np.isin(zone.triangles, body.zones["fixed"].nodes).all(axis=1)
            if inside.any():
                log.warning("%d of %d triangles of the loaded zone lie in the fixed zone: "
                            "their traction is taken by the support (check the zones)",
                            inside.sum(), len(inside))
        elif fixed.any():
            log.warning("%d of %d nodes of the loaded zone are in the fixed zone: their load "
                        "is taken by the support (check the zones)", fixed.sum(), len(fixed))
        self.size = 3 * len(self.nodes)
        self._pos = np.full(body.n_input, -1, dtype=np.int64)  # input node -> control node
        self._pos[self.nodes] = np.arange(len(self.nodes))

        V = body.V
        du, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        ds = body.ds("loaded")
        mass, mass_rows = self._control_matrix(ufl.inner(du, v) * ds)
        n = ufl.FacetNormal(body.mesh)
        P = ufl.Identity(3) - ufl.outer(n, n)
        self.surface_stiffness, _ = self._control_matrix(
            ufl.inner(ufl.grad(du) * P, ufl.grad(v) * P) * ds)
        no = 3 * body.n_owned
        if inner_product == "l2":
            self.mass = mass
            self.B = mass_rows  # boundary mass: control -> owned nodal load
        else:
            self.mass = sp.identity(self.size, format="csr")
            pos, dofs = body.owned_dofs(self.nodes)
            rows = (3 * dofs[:, None] + np.arange(3)).ravel()
            cols = (3 * pos[:, None] + np.arange(3)).ravel()
            self.B = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(no, self.size))
        self.BT = self.B.T.tocsr()
        #: lumped mass weights w: L-BFGS-B works on z = sqrt(w) c
        self.weights = np.asarray(self.mass.sum(axis=1)).ravel()
        self.scale = np.sqrt(self.weights)
        self._owned_nodes_x = body.input_points[body.dof_input[np.arange(body.n_owned)]]

    def _control_matrix(self, a) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """Assemble a bilinear form on the loaded zone as matrices over control dofs.

        Returns:
            (control x control, identical on all ranks), (owned dofs x control).
        """
        body = self.body
        A = fem_petsc.assemble_matrix(_compat.form(a))
        A.assemble()
        indptr, cols, vals = A.getValuesCSR()
        A.destroy()
        # columns are global dofs, possibly of nodes this rank does not hold
        ccol = 3 * self._pos[body.global_input()[cols // 3]] + cols % 3
        rows = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
        keep = (ccol >= 0) & (vals != 0)
        owned_rows = sp.csr_matrix((vals[keep], (rows[keep], ccol[keep])),
                                   shape=(3 * body.n_owned, self.size))
        crow = 3 * self._pos[body.dof_input[rows // 3]] + rows % 3
        keep &= crow >= 0
        parts = body.comm.allgather((crow[keep], ccol[keep], vals[keep]))
        r, c, x = (np.concatenate(p) for p in zip(*parts, strict=True))
        return sp.csr_matrix((x, (r, c)), shape=(self.size, self.size)), owned_rows

    # -- maps ---------------------------------------------------------------------
    def check(self, c: np.ndarray) -> np.ndarray:
        """The control as a float vector of the right size, or a clear error."""
        flat = node_vector(np.asarray(c, dtype=float), len(self.nodes))
        if flat is None:
            raise ValueError(f"control has shape {np.shape(c)}; give ({self.size},) values or "
                             f"({len(self.nodes)}, 3), a row per control node")
        c = flat
        if c.shape != (self.size,):
            raise ValueError(f"control has {c.size} values, expected {self.size} "
                             f"(3 per control node, {len(self.nodes)} nodes)")
        if not np.all(np.isfinite(c)):
            raise ValueError("control has non-finite values")
        return c

    def load(self, c: np.ndarray) -> np.ndarray:
        """Owned nodal load (3 n_owned,) of a control."""
        return self.B @ self.check(c)

    def gradient(self, p_owned: np.ndarray) -> np.ndarray:
        """B^T p: the derivative of a functional of the load, as a control vector."""
        return self.body.sum_over_ranks(self.BT @ p_owned)

    def riesz(self, g: np.ndarray) -> np.ndarray:
        """The gradient in the control's (lumped) inner product, from the derivative g."""
        return g / self.weights

    def uniform(self, value) -> np.ndarray:
        """A control with the same 3-vector on every control node."""
        v = np.asarray(value, dtype=float)
        if v.size != 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"a uniform control takes one finite 3-vector, got {value!r}")
        return np.tile(v.reshape(3), len(self.nodes))

    # -- what a user reads ----------------------------------------------------------
    def nodal_forces(self, c: np.ndarray) -> np.ndarray:
        """Nodal forces (n_input, 3) in input order, zero away from the control."""
        return self.body.to_input_order(self.load(c).reshape(-1, 3), fill=0.0)

    def resultant(self, c: np.ndarray) -> np.ndarray:
        """Resultant force (N) of a control."""
        return self.body.sum_over_ranks(self.load(c).reshape(-1, 3).sum(axis=0))

    def moment(self, c: np.ndarray, point=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Resultant moment (N m) of a control about a point, in the reference configuration."""
        point = as_point(point, "a moment is about a point of 3 finite coordinates")
        f = self.load(c).reshape(-1, 3)
        arm = self._owned_nodes_x - point
        return self.body.sum_over_ranks(np.cross(arm, f).sum(axis=0))

    # -- regularisation -----------------------------------------------------------
    def regularisation(self, reg: Regularisation | None, c: np.ndarray) -> tuple[float, np.ndarray]:
        """Value and derivative of R at c (zero when ``reg`` is None)."""
        if reg is None or (reg.alpha == 0 and reg.beta == 0):
            return 0.0, np.zeros(self.size)
        Qc = reg.alpha * (self.mass @ c) + reg.beta * (self.surface_stiffness @ c)
        return 0.5 * float(c @ Qc), Qc

    def to_optimizer(self, c: np.ndarray) -> np.ndarray:
        """The variable L-BFGS-B sees."""
        return self.scale * c

    def from_optimizer(self, z: np.ndarray) -> np.ndarray:
        return z / self.scale

    def optimizer_gradient(self, g: np.ndarray) -> np.ndarray:
        """The gradient in the optimiser's variable z from the derivative g = dPhi/dc."""
        return g / self.scale


def loaded_edge_length(body: Body) -> float:
    """Mean edge length (m) of the loaded zone's triangles: the mesh's own scale there.

    A length for `SobolevControl` from the discretisation alone: its Riesz map damps
    the node-to-node loads, which pinch P1 cells, by about 1 / (1 + pi^2), and leaves
    loads spread over a few cells nearly as they are.
    """
    tri = body.zones["loaded"].triangles if "loaded" in body.zones else np.empty((0, 3))
    if len(tri) == 0:
        raise ValueError("the body has no loaded triangles to measure")
    return mean_edge(body.input_points, tri)


class SobolevControl(Control):
    """A P1 traction on the loaded zone with the H1(loaded surface) inner product.

    The control vector is that of the ``l2`` parametrisation (the traction in Pa
    at the nodes of the loaded triangles; the same load map B), but its inner
    product is ``(t, s) = int t.s + length^2 grad_G t : grad_G s`` over the loaded
    surface (grad_G the tangential gradient), the Gram matrix G = M + length^2 K
    with the consistent boundary mass M and surface stiffness K. Its Riesz map
    G^-1 damps a traction mode of wavenumber k by 1 / (1 + length^2 k^2): a
    gradient method in this inner product builds the smooth loads first, and an
    early stop keeps details shorter than ``length`` out.

    L-BFGS-B is given z = L^T c (G = L L^T, a dense Cholesky factor: the control
    lives on one surface, a few thousand dofs at most), whose Euclidean inner
    product is G's. This is not a diagonal scaling, so simple bounds on c are
    not simple bounds on z: `liverreg.control_bounds` refuses them. A functional
    must map its derivative by `optimizer_gradient` (not divide by ``scale``).

    Args:
        body: the body; needs a ``loaded`` zone with triangles.
        length: the length scale (m) of the inner product, > 0; default the mesh's
            own scale there, `loaded_edge_length`.
    """

    takes_bounds = False

    def __init__(self, body: Body, length: float | None = None):
        if length is not None and not (np.isfinite(length) and length > 0):
            raise ValueError(f"the H1 length scale must be finite and > 0, got {length}")
        super().__init__(body, "l2")
        self.inner_product = "h1"
        self.length = float(loaded_edge_length(body) if length is None else length)
        #: the Gram matrix of the inner product (dense, identical on every rank)
        self.gram = (self.mass + self.length**2 * self.surface_stiffness).toarray()
        self._chol = scipy.linalg.cholesky(self.gram, lower=True)

    def to_optimizer(self, c: np.ndarray) -> np.ndarray:
        c = np.asarray(c, dtype=float)
        if np.all(np.isinf(c)):  # an absent bound stays absent
            return c.copy()
        if not np.all(np.isfinite(c)):
            raise ValueError("the h1 control takes no bounds (they are not simple bounds "
                             "in its optimiser's variable)")
        return self._chol.T @ c

    def from_optimizer(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        if np.all(np.isinf(z)):
            return z.copy()
        return scipy.linalg.solve_triangular(self._chol, z, lower=True, trans="T")

    def optimizer_gradient(self, g: np.ndarray) -> np.ndarray:
        # Phi(c(z)) with c = L^-T z: dPhi/dz = L^-1 dPhi/dc
        return scipy.linalg.solve_triangular(self._chol, g, lower=True)

    def riesz(self, g: np.ndarray) -> np.ndarray:
        """The gradient in the H1 inner product, G^-1 g."""
        return scipy.linalg.cho_solve((self._chol, True), g)


def make_control(body: Body, name: str) -> Control:
    """The control called ``name`` (one of `CONTROLS`): ``l2`` or ``nodal``, or ``h1``,
    a `SobolevControl` at the loaded zone's mesh scale (`loaded_edge_length`)."""
    if name == "h1":
        return SobolevControl(body)
    if name not in INNER_PRODUCTS:
        raise ValueError(f"control must be one of {CONTROLS}, got {name!r}")
    return Control(body, name)
