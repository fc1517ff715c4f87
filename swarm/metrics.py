"""The paper's quantities of a configuration: pair distances, the Lyapunov function V,
the swarm centre, β_max and the size bound (9), and a stiffness estimate for dt."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from swarm.control import single_integrator_swarm
from swarm.potentials import Potential

__all__ = ["beta_max", "center", "equilibrium_residual", "lyapunov", "lyapunov_series",
           "max_speed", "min_pair_distance", "min_pair_distance_series", "pair_betas",
           "size_bound", "speeds", "stiffness"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


def pair_betas(q: FloatArray) -> FloatArray:
    """β_ij = ‖q_i − q_j‖² of every unordered pair i < j, (..., N (N−1) / 2) [m²] from
    positions (..., N, 2)."""
    iu, ju = np.triu_indices(q.shape[-2], k=1)
    diff = q[..., iu, :] - q[..., ju, :]
    return np.asarray(np.einsum("...ij,...ij->...i", diff, diff), dtype=np.float64)


def min_pair_distance(q: FloatArray) -> float:
    """min_{i<j} ‖q_i − q_j‖ [m]."""
    return float(np.sqrt(pair_betas(q).min()))


def min_pair_distance_series(q: FloatArray) -> FloatArray:
    """min_{i<j} ‖q_i − q_j‖ of each configuration of q (K, N, 2), (K,) [m]."""
    return np.asarray(np.sqrt(pair_betas(q).min(axis=-1)), dtype=np.float64)


def lyapunov(q: FloatArray, edges: IntArray, potential: Potential) -> float:
    """V = Σ_i (γ_i + Σ_{j≠i} V_ij) = Σ_{(i,j)∈E} β_ij + 2 Σ_{i<j} V(β_ij)."""
    diff = q[edges[:, 0]] - q[edges[:, 1]] if len(edges) else np.zeros((0, 2))
    attraction = float(np.einsum("ij,ij->", diff, diff))
    return attraction + 2.0 * float(potential.value(pair_betas(q)).sum())


def lyapunov_series(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """V of each configuration of q (K, N, 2), (K,)."""
    if len(edges):
        diff = q[:, edges[:, 0]] - q[:, edges[:, 1]]
        attraction = np.einsum("kij,kij->k", diff, diff)
    else:
        attraction = np.zeros(len(q))
    repulsion = potential.value(pair_betas(q)).sum(axis=-1)
    return np.asarray(attraction + 2.0 * repulsion, dtype=np.float64)


def center(q: FloatArray) -> FloatArray:
    """Swarm centre q̄ = (1/N) Σ q_i, (2,) [m]."""
    return np.asarray(q.mean(axis=0), dtype=np.float64)


def beta_max(q: FloatArray) -> float:
    """β_max = max_{i,j} ‖q_i − q_j‖² [m²]."""
    return float(pair_betas(q).max()) if len(q) > 1 else 0.0


def size_bound(rho_bar: float, n: int) -> float:
    """Theorem 4, bound (9): β_max ≤ 2 ρ̄ N (N − 1)² [m²]."""
    return 2.0 * rho_bar * n * (n - 1) ** 2


def max_speed(u: FloatArray, kinematics: str = "single_integrator") -> float:
    """The fastest robot's speed [m/s]: ‖(vx, vy)‖ of a single integrator's command, |v| of a
    unicycle's (v, ω); u (N, 2)."""
    return float(speeds(u, kinematics).max()) if len(u) else 0.0


def speeds(u: FloatArray, kinematics: str = "single_integrator") -> FloatArray:
    """Each robot's speed [m/s], (..., N) from commands (..., N, 2)."""
    if kinematics == "unicycle":
        return np.asarray(np.abs(u[..., 0]), dtype=np.float64)
    return np.asarray(np.sqrt((u * u).sum(axis=-1)), dtype=np.float64)


def stiffness(potential: Potential, q: FloatArray, edges: IntArray) -> float:
    """An estimate of the largest eigenvalue magnitude of the closed loop's Jacobian [1/s].

    Two sources: the Laplacian at the start (attraction), and a pair in the repulsive
    equilibrium where attraction balances repulsion, 1 + 2ρ(β*) = 0, where the relative
    coordinate has rate 8 |ρ'(β*)| β* (the equilibria the swarm converges to). Forward
    integration with period dt is stable only for dt · stiffness < 2.
    """
    n = len(q)
    degree = np.bincount(edges.ravel(), minlength=n) if len(edges) else np.zeros(n)
    lap = 2.0 * float(degree.max()) if n else 0.0
    # β* solves 1 + 2 ρ(β) = 0 on (0, cut-off): ρ rises from −∞ to 0, bisect in log β.
    lo, hi = 1e-300, potential.d**2 * (1.0 / 3.0 if potential.kind == "paper" else 1.0)
    if float(1.0 + 2.0 * potential.rho(np.array(hi * (1 - 1e-12)))) < 0:
        return lap
    for _ in range(200):
        mid = np.sqrt(lo * hi)
        if 1.0 + 2.0 * float(potential.rho(np.array(mid))) < 0:
            lo = mid
        else:
            hi = mid
    b = float(np.sqrt(lo * hi))
    pair = 8.0 * abs(float(potential.rho_prime(np.array(b)))) * b
    return max(lap, pair)


def equilibrium_residual(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """‖f_i‖ = ‖((L + 2 R₂) q)_i‖ for every agent (N,) [m/s]: zero exactly at the equilibria
    of Theorems 1 and 5 (all pairs within d found by brute force)."""
    n = len(q)
    ii, jj = np.nonzero(~np.eye(n, dtype=bool))
    off = q[jj] - q[ii]
    near = np.einsum("ij,ij->i", off, off) <= potential.d**2
    pairs = np.stack([ii[near], jj[near]], axis=1).astype(np.intp)
    u = single_integrator_swarm(q, edges, pairs, potential)
    return np.asarray(np.sqrt((u * u).sum(axis=1)), dtype=np.float64)
