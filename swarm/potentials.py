"""Repulsive potentials V(β) and ρ = ∂V/∂β of the paper, with β = ‖q_i − q_j‖² [m²].

Both satisfy the paper's requirements 1)-4): a function of β, V → ∞ as β → 0, C¹, and zero
(with zero gradient) beyond the cut-off.

- ``log_barrier``: V = k (ln(d²/β) + β/d² − 1) for β < d², else 0;
  ρ = k (1/d² − 1/β), so |ρ| ≤ k/β and the size bound (9) holds with ρ̄ = k.
- ``paper``: V = a / (β (d² − β)²) − h for β < d²/3, else 0, with a = 4 h d⁶ / 27, the
  construction the paper's parameters point to (C¹ at d²/3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, TypeVar

import numpy as np
import numpy.typing as npt

__all__ = [
    "FloatArray",
    "Potential",
    "log_barrier_rho",
    "log_barrier_value",
    "paper_a",
    "paper_rho",
    "paper_value",
]

FloatArray = npt.NDArray[np.float64]
F = TypeVar("F", float, FloatArray)


# ρ inside the cut-off, one formula for an array (rho) and for one pair (Potential.rho_one).
def _log_barrier_rho_inside(b: F, d2: float, k: float) -> F:
    return k * (1.0 / d2 - 1.0 / b)


def _paper_rho_inside(b: F, d2: float, a: float) -> F:
    return -a * (d2 - 3.0 * b) / (b * b * (d2 - b) ** 3)


def log_barrier_value(beta: FloatArray, d: float, k: float) -> FloatArray:
    """V(β) of ``log_barrier`` [m²], same shape as ``beta``."""
    beta = np.asarray(beta, dtype=np.float64)
    d2 = d * d
    inside = beta < d2
    b = np.where(inside, beta, d2)
    with np.errstate(divide="ignore"):
        v = k * (np.log(d2 / b) + b / d2 - 1.0)
    return np.where(inside, v, 0.0)


def log_barrier_rho(beta: FloatArray, d: float, k: float) -> FloatArray:
    """ρ = ∂V/∂β of ``log_barrier`` (dimensionless), ≤ 0 inside d, 0 beyond."""
    beta = np.asarray(beta, dtype=np.float64)
    d2 = d * d
    inside = beta < d2
    b = np.where(inside, beta, d2)
    with np.errstate(divide="ignore"):
        r = _log_barrier_rho_inside(b, d2, k)
    return np.where(inside, r, 0.0)


def paper_a(d: float, h: float) -> float:
    """a = 4 h d⁶ / 27, which makes ``paper`` C¹ at β = d²/3."""
    return 4.0 * h * d**6 / 27.0


def paper_value(beta: FloatArray, d: float, h: float) -> FloatArray:
    """V(β) of ``paper``: a / (β (d² − β)²) − h for β < d²/3, else 0."""
    beta = np.asarray(beta, dtype=np.float64)
    d2 = d * d
    cut = d2 / 3.0
    inside = beta < cut
    b = np.where(inside, beta, cut)
    with np.errstate(divide="ignore"):
        v = paper_a(d, h) / (b * (d2 - b) ** 2) - h
    return np.where(inside, v, 0.0)


def paper_rho(beta: FloatArray, d: float, h: float) -> FloatArray:
    """ρ of ``paper``: −a (d² − 3β) / (β² (d² − β)³) for β < d²/3, else 0."""
    beta = np.asarray(beta, dtype=np.float64)
    d2 = d * d
    cut = d2 / 3.0
    inside = beta < cut
    b = np.where(inside, beta, cut)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = _paper_rho_inside(b, d2, paper_a(d, h))
    return np.where(inside, r, 0.0)


class _LogBarrier:
    """``log_barrier``: zero from β = d², gain k [m²]; |ρ| ≤ k/β, so ρ̄ = k everywhere."""

    gain_key = "k"
    rho_bar_source = "k (|rho| <= k/beta everywhere)"

    @staticmethod
    def cut(d2: float) -> float:
        return d2

    @staticmethod
    def value(beta: FloatArray, d: float, gain: float) -> FloatArray:
        return log_barrier_value(beta, d, gain)

    @staticmethod
    def rho(beta: FloatArray, d: float, gain: float) -> FloatArray:
        return log_barrier_rho(beta, d, gain)

    @staticmethod
    def rho_inside(beta: float, d: float, gain: float) -> float:
        return _log_barrier_rho_inside(beta, d * d, gain)

    @staticmethod
    def curvature(beta: FloatArray, d: float, gain: float) -> FloatArray:
        d2 = d * d
        inside = beta < d2
        b = np.where(inside, beta, d2)
        with np.errstate(divide="ignore"):
            return np.where(inside, gain / b, 0.0)

    @staticmethod
    def rho_bar(beta: FloatArray, d: float, gain: float) -> float:
        return gain


class _Paper:
    """``paper``: zero from β = d²/3, gain h (dimensionless); |ρ|·β is unbounded as β → 0, so
    ρ̄ is max |ρ(β)|·β over the pair distances given."""

    gain_key = "h"
    rho_bar_source = "max |rho(beta)| beta over the final pair distances"

    @staticmethod
    def cut(d2: float) -> float:
        return d2 / 3.0

    @staticmethod
    def value(beta: FloatArray, d: float, gain: float) -> FloatArray:
        return paper_value(beta, d, gain)

    @staticmethod
    def rho(beta: FloatArray, d: float, gain: float) -> FloatArray:
        return paper_rho(beta, d, gain)

    @staticmethod
    def rho_inside(beta: float, d: float, gain: float) -> float:
        return _paper_rho_inside(beta, d * d, paper_a(d, gain))

    @staticmethod
    def curvature(beta: FloatArray, d: float, gain: float) -> FloatArray:
        d2 = d * d
        inside = beta < d2 / 3.0
        b = np.where(inside, beta, d2 / 6.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = -_paper_rho_inside(b, d2, paper_a(d, gain)) * (
                3.0 * b / (d2 - 3.0 * b) + 2.0 - 3.0 * b / (d2 - b)
            )
        return np.where(inside, c, 0.0)

    @staticmethod
    def rho_bar(beta: FloatArray, d: float, gain: float) -> float:
        rho = paper_rho(beta, d, gain)
        return float(np.max(np.abs(rho) * beta)) if beta.size else 0.0


# Each kind's formulas, in one place: Potential looks its kind up here, once.
KINDS: dict[str, type[_LogBarrier] | type[_Paper]] = {"log_barrier": _LogBarrier, "paper": _Paper}


@dataclass(frozen=True)
class Potential:
    """A repulsive potential chosen by the scenario.

    Attributes:
        kind: ``log_barrier`` or ``paper`` (their formulas: :data:`KINDS`).
        d: sensing radius [m]; the potential is zero beyond it.
        gain: ``k`` of log_barrier [m²] or ``h`` of paper (dimensionless).
    """

    kind: Literal["log_barrier", "paper"]
    d: float
    gain: float

    @property
    def shape(self) -> type[_LogBarrier] | type[_Paper]:
        return KINDS[self.kind]

    @property
    def gain_key(self) -> str:
        """The gain's key in ``[potential]``: ``k`` or ``h``."""
        return self.shape.gain_key

    @property
    def cut(self) -> float:
        """β [m²] from which V and ρ are zero: d² (log_barrier) or d²/3 (paper)."""
        return self.shape.cut(self.d * self.d)

    def value(self, beta: FloatArray) -> FloatArray:
        """V(β), same shape as ``beta``."""
        return self.shape.value(beta, self.d, self.gain)

    def rho(self, beta: FloatArray) -> FloatArray:
        """ρ(β) = ∂V/∂β, same shape as ``beta``."""
        return self.shape.rho(beta, self.d, self.gain)

    def rho_one(self, beta: float) -> float:
        """ρ(β) of one pair, in plain floats (the per-agent law's: numpy's cost per call on
        a handful of pairs outweighed the arithmetic). −inf at β = 0, as :meth:`rho`."""
        shape = KINDS[self.kind]
        if beta >= shape.cut(self.d * self.d):
            return 0.0
        return shape.rho_inside(beta, self.d, self.gain) if beta > 0.0 else -math.inf

    def curvature(self, beta: FloatArray) -> FloatArray:
        """ρ'(β)·β (≥ 0), exactly: k/β for log_barrier inside d;
        |ρ| (3β/(d² − 3β) + 2 − 3β/(d² − β)) for paper inside d/√3, which with x = β/d² is
        (8h/27d²)(1 − 4x + 6x²)/(x²(1 − x)⁴); 0 beyond. Both decrease in β where non-zero
        (for paper the log-derivative (12x − 4)/(6x² − 4x + 1) + (6x − 2)/(x(1 − x)) is
        negative on (0, 1/3)), so the value at a pair's closest approach bounds it over a step
        (metrics.sampling_rise_bound)."""
        return self.shape.curvature(np.asarray(beta, dtype=np.float64), self.d, self.gain)

    def rho_prime(self, beta: FloatArray, rel_step: float = 1e-6) -> FloatArray:
        """∂ρ/∂β by a central difference (used only for the stiffness estimate)."""
        beta = np.asarray(beta, dtype=np.float64)
        h = rel_step * beta
        return (self.rho(beta + h) - self.rho(beta - h)) / (2.0 * h)

    def rho_bar(self, beta: FloatArray) -> float:
        """ρ̄ of the size bound (9): k for log_barrier (|ρ| ≤ k/β everywhere); for ``paper``,
        whose |ρ|·β is unbounded as β → 0, max |ρ(β)|·β over the given pair distances."""
        return self.shape.rho_bar(np.asarray(beta, dtype=np.float64), self.d, self.gain)
