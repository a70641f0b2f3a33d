r"""Local model quantities the gain rules need: values, gradients and Hessians in scaled units.

For a :class:`~cbf_tune.plant_api.CasadiPlant` the Hessians are CasADi's exact second
derivatives of the plant's own symbolic graph (:func:`casadi_hessians`); for any other
plant with :meth:`~cbf_tune.plant_api.Plant.exact`, central differences of the exact
gradient (:func:`fd_hessians`). Everything is returned in the scaled coordinates of a
:class:`~cbf_tune.core.scaling.Scaling` (u, J_u, h_u).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.scaling import Scaling
from ..errors import ParameterError, PlantError
from ..plant_api.base import CasadiPlant, Plant

__all__ = ["LocalData", "casadi_hessians", "evaluate", "fd_hessians", "hessians"]


def casadi_hessians(plant: CasadiPlant, theta: Any, *, t: float = 0.0) -> tuple[np.ndarray, ...]:
    """Exact Hessians of J and h at settings ``theta`` (B, n):
    :meth:`CasadiPlant.hessians <cbf_tune.plant_api.CasadiPlant.hessians>`, always batched.

    Returns
    -------
    H_J : ndarray (B, n, n)
    H_h : ndarray (B, m, n, n)
    """
    return plant.hessians(np.atleast_2d(np.asarray(theta, dtype=float)), t=t)


def fd_hessians(
    plant: Plant, theta: Any, *, t: float = 0.0, eps: float = 1e-5
) -> tuple[np.ndarray, np.ndarray]:
    """Hessians by central differences of the exact gradient (any plant with ``exact``).

    The error is O(eps²·|∂⁴|) plus rounding ~1e-16·|∇|/eps; eps is in the plant's knob
    units.
    """
    th = np.atleast_2d(np.asarray(theta, dtype=float))
    B, n = th.shape
    E = np.eye(n) * eps
    pts = np.concatenate([th[:, None, :] + E[None], th[:, None, :] - E[None]], axis=1)
    ex = plant.exact(pts.reshape(-1, n), t=t)
    gJ = np.asarray(ex.grad_J).reshape(B, 2, n, n)
    gh = np.asarray(ex.grad_h).reshape(B, 2, n, -1, n)
    HJ = (gJ[:, 0] - gJ[:, 1]) / (2 * eps)  # [b, i(direction), j]
    Hh = (gh[:, 0] - gh[:, 1]) / (2 * eps)  # [b, i, m, j]
    HJ = 0.5 * (HJ + np.swapaxes(HJ, 1, 2))
    Hh = np.transpose(Hh, (0, 2, 1, 3))
    Hh = 0.5 * (Hh + np.swapaxes(Hh, 2, 3))
    return HJ, Hh


def hessians(
    plant: Plant, theta: Any, *, t: float = 0.0, method: str = "auto"
) -> tuple[np.ndarray, np.ndarray]:
    """Hessians of J and h at ``theta``: ``"casadi"`` (exact; the default for a CasadiPlant),
    or ``"fd"`` (central differences of the exact gradient; the default otherwise, and the
    cheaper choice for very large graphs such as the LEBT's integrator).
    """
    if method not in ("auto", "casadi", "fd"):
        raise ParameterError(f"method must be 'auto', 'casadi' or 'fd', got {method!r}")
    if method == "fd" and plant.has_exact:
        return fd_hessians(plant, theta, t=t)
    if isinstance(plant, CasadiPlant):
        return casadi_hessians(plant, theta, t=t)
    if not plant.has_exact:
        raise PlantError(
            f"plant {plant.name!r} has no model (no exact()); design its gains from a probe "
            f"(cbf_tune.design.design_from_probe)"
        )
    return fd_hessians(plant, theta, t=t)


@dataclass(frozen=True)
class LocalData:
    """Model quantities at P points, in scaled units (u, J_u, h_u).

    Attributes
    ----------
    u : (P, n)
    J : (P,)
    h : (P, m)
    grad_J : (P, n)
    grad_h : (P, m, n)
    H_J : (P, n, n)
    H_h : (P, m, n, n)
    """

    u: np.ndarray
    J: np.ndarray
    h: np.ndarray
    grad_J: np.ndarray
    grad_h: np.ndarray
    H_J: np.ndarray
    H_h: np.ndarray

    @property
    def size(self) -> int:
        return self.u.shape[0]

    def take(self, idx: Any) -> LocalData:
        """The points selected by ``idx`` (an index array or boolean mask)."""
        return LocalData(*(np.asarray(getattr(self, f))[idx] for f in self.__dataclass_fields__))


def evaluate(
    plant: Plant, scaling: Scaling, u: Any, *, t: float = 0.0, method: str = "auto"
) -> LocalData:
    """J, h, gradients and Hessians at scaled settings ``u`` (P, n), in scaled units
    (``method``: see :func:`hessians`)."""
    uu = np.atleast_2d(np.asarray(u, dtype=float))
    th = np.clip(scaling.to_raw(uu), plant.lower, plant.upper)
    ex = plant.exact(th, t=t)
    HJ, Hh = hessians(plant, th, t=t, method=method)
    m = np.asarray(ex.h).reshape(uu.shape[0], -1).shape[1]
    hs = np.broadcast_to(np.array(scaling.h_scale), (m,))
    return LocalData(
        u=uu,
        J=np.asarray(scaling.J_to_scaled(np.asarray(ex.J).reshape(-1))),
        h=np.asarray(scaling.h_to_scaled(np.asarray(ex.h).reshape(uu.shape[0], m))),
        grad_J=scaling.grad_J_to_scaled(np.asarray(ex.grad_J).reshape(uu.shape)),
        grad_h=scaling.grad_h_to_scaled(np.asarray(ex.grad_h).reshape(uu.shape[0], m, -1)),
        H_J=scaling.hessian_to_scaled(HJ),
        H_h=np.stack([scaling.hessian_to_scaled(Hh[:, j], hs[j]) for j in range(m)], axis=1),
    )
