"""Materials as strain-energy densities in UFL.

Each material gives psi(F), the stored energy per unit reference volume as a
function of the deformation gradient F = I + grad u. The residual and tangent of
the forward model are its derivatives (`ufl.derivative`), so a new material is one
method.
"""

from __future__ import annotations

import logging
import numbers
from dataclasses import dataclass

import numpy as np
import ufl

log = logging.getLogger("liverreg")

#: Poisson's ratios above this are warned about: P1 tetrahedra lock near 0.5 (the
#: paper's hyperelastic liver uses 0.49, which stays below)
NEARLY_INCOMPRESSIBLE = 0.495


@dataclass(frozen=True)
class Material:
    """An isotropic material given by Young's modulus E (Pa) and Poisson's ratio nu.

    Raises:
        ValueError: unless E > 0 and 0 <= nu < 0.5. Above `NEARLY_INCOMPRESSIBLE`
            a warning is logged: P1 tetrahedra lock.
    """

    E: float
    nu: float

    #: whether the equilibrium equation is linear in u (one factorisation serves all loads)
    is_linear = False

    def __post_init__(self):
        for name in ("E", "nu"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise ValueError(f"{name} must be a number, got {v!r}")
        if not (self.E > 0 and np.isfinite(self.E)):
            raise ValueError(f"Young's modulus E must be positive and finite, got {self.E}")
        if not 0 <= self.nu < 0.5:
            raise ValueError(f"Poisson's ratio nu must be in [0, 0.5), got {self.nu}")
        if self.nu > NEARLY_INCOMPRESSIBLE:
            log.warning("Poisson's ratio nu = %g is close to 0.5: linear tetrahedra lock "
                        "(volumetric locking), so displacements come out too small and the "
                        "estimated forces too large; results are doubtful above nu = %g",
                        self.nu, NEARLY_INCOMPRESSIBLE)

    @property
    def mu(self) -> float:
        """Shear modulus (first Lamé parameter's partner)."""
        return self.E / (2 * (1 + self.nu))

    @property
    def lmbda(self) -> float:
        """First Lamé parameter."""
        return self.E * self.nu / ((1 + self.nu) * (1 - 2 * self.nu))

    def psi(self, F):
        """Strain-energy density (UFL) at deformation gradient F."""
        raise NotImplementedError

    def first_piola(self, F):
        """First Piola-Kirchhoff stress dpsi/dF (UFL), e.g. for manufactured solutions."""
        F = ufl.variable(F)
        return ufl.diff(self.psi(F), F)


@dataclass(frozen=True)
class LinearElastic(Material):
    """Small-strain linear elasticity: psi = mu eps:eps + lambda/2 tr(eps)^2."""

    is_linear = True

    def psi(self, F):
        eps = ufl.sym(F - ufl.Identity(F.ufl_shape[0]))
        return self.mu * ufl.inner(eps, eps) + self.lmbda / 2 * ufl.tr(eps) ** 2


@dataclass(frozen=True)
class SaintVenantKirchhoff(Material):
    """Saint Venant-Kirchhoff: psi = mu E:E + lambda/2 tr(E)^2, E = (C - I)/2."""

    def psi(self, F):
        d = F.ufl_shape[0]
        Egl = (F.T * F - ufl.Identity(d)) / 2
        return self.mu * ufl.inner(Egl, Egl) + self.lmbda / 2 * ufl.tr(Egl) ** 2


@dataclass(frozen=True)
class NeoHookean(Material):
    """Compressible neo-Hookean: psi = mu/2 (tr C - 3) - mu ln J + lambda/2 (ln J)^2."""

    def psi(self, F):
        d = F.ufl_shape[0]
        J = ufl.det(F)
        return (self.mu / 2 * (ufl.tr(F.T * F) - d) - self.mu * ufl.ln(J)
                + self.lmbda / 2 * ufl.ln(J) ** 2)


MATERIALS = {"linear": LinearElastic, "svk": SaintVenantKirchhoff, "neohookean": NeoHookean}
ALIASES = {"neo-hookean": "neohookean", "neo_hookean": "neohookean",
           "saint-venant-kirchhoff": "svk", "st-venant-kirchhoff": "svk"}


def material(name: str, E: float, nu: float) -> Material:
    """A material by name: ``linear``, ``svk`` or ``neohookean``."""
    try:  # (the command line's spellings too: neo-hookean, saint-venant-kirchhoff)
        cls = MATERIALS[ALIASES.get(name.lower(), name.lower())]
    except (KeyError, AttributeError):
        raise ValueError(f"unknown material {name!r}; choose one of {sorted(MATERIALS)}") from None
    return cls(E, nu)
