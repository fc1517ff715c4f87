"""The paper's quantities of a configuration: pair distances, the Lyapunov function V,
the swarm centre, β_max and the size bound (9), and a stiffness estimate for dt.

Every quantity is exact. Up to ``ALL_PAIRS_MAX`` bodies they are computed over all pairs (a
figure's nine agents, every tick at once); beyond, from the pairs a cell list finds
(:mod:`swarm.pairs`): V's repulsive part and ρ̄ vanish beyond d, the minimum distance is
searched in widening radii, β_max is the squared diameter of the convex hull. Nothing is
quadratic in N there, so a run of 10⁵ agents has its report.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from swarm import pairs
from swarm.control import single_integrator_swarm
from swarm.potentials import Potential

__all__ = [
    "ALL_PAIRS_MAX",
    "beta_max",
    "center",
    "close_betas",
    "diameter_squared",
    "distance_and_lyapunov",
    "distance_and_lyapunov_series",
    "equilibrium_field",
    "equilibrium_residual",
    "first_order_rise",
    "lyapunov",
    "lyapunov_series",
    "max_speed",
    "min_pair_distance",
    "min_pair_distance_series",
    "pair_betas",
    "sampling_rise_bound",
    "size_bound",
    "speeds",
    "stiffness",
]

# Up to this many bodies every pair is formed (N (N − 1) / 2 = 8128 of them, all ticks at once
# in one array); beyond it, a cell list. Both are exact; tests hold them equal.
ALL_PAIRS_MAX = 128

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


def pair_betas(q: FloatArray) -> FloatArray:
    """β_ij = ‖q_i − q_j‖² of every unordered pair i < j, (..., N (N−1) / 2) [m²] from
    positions (..., N, 2)."""
    iu, ju = np.triu_indices(q.shape[-2], k=1)
    diff = q[..., iu, :] - q[..., ju, :]
    return np.asarray(np.einsum("...ij,...ij->...i", diff, diff), dtype=np.float64)


def close_betas(q: FloatArray, r: float) -> FloatArray:
    """β_ij of every unordered pair within r (others are left out), from positions (N, 2)."""
    if len(q) <= ALL_PAIRS_MAX:
        b = pair_betas(q)
        return b[b <= r * r]
    return pairs.close_pairs(q, r)[2]


def min_pair_distance(q: FloatArray) -> float:
    """min_{i<j} ‖q_i − q_j‖ [m]."""
    if len(q) <= ALL_PAIRS_MAX:
        return float(np.sqrt(pair_betas(q).min()))
    # a first radius that holds a pair: the square around the swarm cut in √N × √N cells
    # of this size has a cell with two bodies in it (fewer cells than bodies)
    span = float(np.ptp(q, axis=0).max())
    return pairs.min_distance(q, 1.5 * span / (np.sqrt(len(q)) - 1.0) if span > 0 else 1.0)


def min_pair_distance_series(q: FloatArray) -> FloatArray:
    """min_{i<j} ‖q_i − q_j‖ of each configuration of q (K, N, 2), (K,) [m]."""
    if q.shape[-2] <= ALL_PAIRS_MAX:
        return np.asarray(np.sqrt(pair_betas(q).min(axis=-1)), dtype=np.float64)
    return np.array([min_pair_distance(qk) for qk in q], dtype=np.float64)


def distance_and_lyapunov_series(
    q: FloatArray, edges: IntArray, potential: Potential
) -> tuple[FloatArray, FloatArray]:
    """(min_{i<j} ‖q_i − q_j‖ [m], V) of each configuration of q (K, N, 2), both (K,): past
    ALL_PAIRS_MAX bodies from one search for the pairs within d per tick (the closest pair
    is among them whenever any pair is within d)."""
    if q.shape[-2] <= ALL_PAIRS_MAX:
        return min_pair_distance_series(q), lyapunov_series(q, edges, potential)
    dmin, v = np.empty(len(q)), np.empty(len(q))
    for k, qk in enumerate(q):
        dmin[k], v[k] = distance_and_lyapunov(qk, edges, potential)
    return dmin, v


def distance_and_lyapunov(
    q: FloatArray, edges: IntArray, potential: Potential, betas: FloatArray | None = None
) -> tuple[float, float]:
    """(min_{i<j} ‖q_i − q_j‖ [m], V) of one configuration (N, 2) through the pairs within d:
    their β (of each unordered pair once, i then j ascending, as swarm.pairs.close_pairs
    gives them) if the caller has them already (the batch simulator's step found them)."""
    if betas is None:
        betas = pairs.close_pairs(q, potential.d)[2]
    dmin = float(np.sqrt(betas.min())) if len(betas) else min_pair_distance(q)
    return dmin, float(_attraction(q, edges)) + 2.0 * float(potential.value(betas).sum())


def _attraction(q: FloatArray, edges: IntArray) -> FloatArray:
    """Σ_{(i,j)∈E} β_ij of each configuration of q (..., N, 2), (...)."""
    if not len(edges):
        return np.zeros(q.shape[:-2])
    diff = q[..., edges[:, 0], :] - q[..., edges[:, 1], :]
    return np.asarray(np.einsum("...ij,...ij->...", diff, diff), dtype=np.float64)


def lyapunov(q: FloatArray, edges: IntArray, potential: Potential) -> float:
    """V = Σ_i (γ_i + Σ_{j≠i} V_ij) = Σ_{(i,j)∈E} β_ij + 2 Σ_{i<j} V(β_ij)."""
    betas = pair_betas(q) if len(q) <= ALL_PAIRS_MAX else close_betas(q, potential.d)
    return float(_attraction(q, edges)) + 2.0 * float(potential.value(betas).sum())


def lyapunov_series(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """V of each configuration of q (K, N, 2), (K,)."""
    if q.shape[-2] > ALL_PAIRS_MAX:
        return np.array([lyapunov(qk, edges, potential) for qk in q], dtype=np.float64)
    repulsion = potential.value(pair_betas(q)).sum(axis=-1)
    return np.asarray(_attraction(q, edges) + 2.0 * repulsion, dtype=np.float64)


def center(q: FloatArray) -> FloatArray:
    """Swarm centre q̄ = (1/N) Σ q_i, (2,) [m]."""
    return np.asarray(q.mean(axis=0), dtype=np.float64)


def beta_max(q: FloatArray) -> float:
    """β_max = max_{i,j} ‖q_i − q_j‖² [m²]."""
    if len(q) < 2:
        return 0.0
    if len(q) <= ALL_PAIRS_MAX:
        return float(pair_betas(q).max())
    return diameter_squared(q)


def _outside_octagon(q: FloatArray) -> FloatArray:
    """The points not strictly inside the octagon of q's extreme points along x, y and the
    diagonals (Akl and Toussaint): no hull vertex is inside it, and of points spread uniformly
    few are left for the hull's Python loop."""
    if len(q) < 16:
        return q
    dirs = np.array(
        [[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], dtype=np.float64
    )
    ext = q[np.argmax(q @ dirs.T, axis=0)]  # (8, 2), counter-clockwise
    a, b = ext, np.roll(ext, -1, axis=0)
    edge = b - a  # inside: strictly left of every edge
    rel = q[:, None, :] - a[None, :, :]
    cross = edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]
    degenerate = (edge == 0).all(axis=1)  # two extremes the same point: no edge
    inside = ((cross > 0) | degenerate[None, :]).all(axis=1)
    return np.asarray(q[~inside], dtype=np.float64)


def _hull(q: FloatArray) -> FloatArray:
    """The convex hull's vertices, counter-clockwise (Andrew's monotone chain), (H, 2)."""
    pts = np.unique(_outside_octagon(q), axis=0)  # sorted by x, then y
    if len(pts) <= 2:
        return pts
    rows = pts.tolist()

    def chain(points: list[list[float]]) -> list[list[float]]:
        out: list[list[float]] = []
        for p in points:
            while (
                len(out) >= 2
                and (
                    (out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                    - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])
                )
                <= 0
            ):
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(rows), chain(rows[::-1])
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


def diameter_squared(q: FloatArray) -> float:
    """max_{i,j} ‖q_i − q_j‖² [m²] from the convex hull: the farthest pair is two of its
    vertices. O(N log N), then the hull's pairs in blocks (a hull of H vertices: H² / 2)."""
    hull = _hull(q)
    best = 0.0
    block = max(1, 4_000_000 // max(len(hull), 1))
    for a in range(0, len(hull), block):
        diff = hull[a : a + block, None, :] - hull[None, :, :]
        best = max(best, float(np.einsum("ijk,ijk->ij", diff, diff).max()))
    return best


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
    lo, hi = 1e-300, potential.cut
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


def sampling_rise_bound(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """How much V may rise over each sampled step of a trajectory q (K, N, 2) whose first-order
    change ∇V(q_k)·Δq_k is not positive (the unicycle law with v's sign from the heading over
    the step, control.unicycle), (K − 1,) [m²].

    V(q + Δq) − V(q) − ∇V(q)·Δq is, along the segment q + tΔq, t ∈ [0, 1]: exactly
    Σ_E ‖δ_ij‖² for the attraction (δ_ij = Δq_i − Δq_j), and for each pair's 2 V(β) at most
    sup g'' with g(t) = V(β(t)), g'' = ρ'(β) β'² + ρ(β) β'' ≤ ρ'(β) 4 β ‖δ_ij‖² (ρ ≤ 0,
    β'' = 2‖δ‖² ≥ 0, |β'| ≤ 2 √β ‖δ‖), so at most 4 ‖δ_ij‖² ρ'(β_min) β_min with β_min the
    pair's closest approach on the segment (ρ'β decreases in β: Potential.curvature). The
    derivation is the README's "Unicycles in sampled time".
    """
    out = np.zeros(max(len(q) - 1, 0))
    for k in range(len(q) - 1):
        dq = q[k + 1] - q[k]
        attract = _attraction(dq, edges)
        reach = potential.d + 2.0 * float(np.sqrt((dq * dq).sum(axis=1)).max())
        i, j, _ = pairs.close_pairs(q[k], reach)
        p, delta = q[k][j] - q[k][i], dq[j] - dq[i]
        dd = np.einsum("ij,ij->i", delta, delta)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(np.where(dd > 0, -np.einsum("ij,ij->i", p, delta) / dd, 0.0), 0.0, 1.0)
        closest = p + t[:, None] * delta
        beta_min = np.einsum("ij,ij->i", closest, closest)
        out[k] = float(attract) + float((4.0 * dd * potential.curvature(beta_min)).sum())
    return out


def first_order_rise(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """Σ_i max(0, 2 f_i(q_k)·Δq_i) of each step of a trajectory q (K, N, 2), (K − 1,) [m²]:
    how much the robots whose own first-order change of V was positive added. Zero for the
    unicycle law with v's sign from the heading over the step, whenever each robot's f is the
    one computed here (lockstep: every member acts on the tick's exact poses)."""
    out = np.zeros(max(len(q) - 1, 0))
    for k in range(len(q) - 1):
        c = 2.0 * np.einsum("ij,ij->i", equilibrium_field(q[k], edges, potential), q[k + 1] - q[k])
        out[k] = float(c[c > 0].sum())
    return out


def equilibrium_field(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """f_i = ((L + 2 R₂) q)_i for every agent (N, 2) [m/s], every pair within d: ∇V / 2, the
    negative of law (5)'s command before saturation."""
    return -single_integrator_swarm(q, edges, pairs.ordered_pairs(q, potential.d), potential)


def equilibrium_residual(q: FloatArray, edges: IntArray, potential: Potential) -> FloatArray:
    """‖f_i‖ for every agent (N,) [m/s] (:func:`equilibrium_field`): zero exactly at the
    equilibria of Theorems 1 and 5."""
    f = equilibrium_field(q, edges, potential)
    return np.asarray(np.sqrt((f * f).sum(axis=1)), dtype=np.float64)
