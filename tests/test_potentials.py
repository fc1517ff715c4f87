"""Potentials V(β) and ρ = ∂V/∂β (README "Control maths"): barrier, cut-off, C¹, gradient,
bounds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarm.potentials import Potential, paper_a

# (kind, d [m], gain): metre scale for both, and the paper's own scale d² = 1e-5, h = 1.
POTENTIALS = [
    Potential("log_barrier", 1.0, 0.05),
    Potential("log_barrier", 0.3, 2.0),
    Potential("paper", 1.0, 1.0),
    Potential("paper", float(np.sqrt(1e-5)), 1.0),
]
IDS = [f"{p.kind}-d{p.d:.3g}-g{p.gain:g}" for p in POTENTIALS]


def _cutoff(p: Potential) -> float:
    """Where V and ρ become zero [m²]: d² for log_barrier, d²/3 for paper."""
    return p.d**2 if p.kind == "log_barrier" else p.d**2 / 3.0


def _potentials() -> st.SearchStrategy[Potential]:
    d = st.floats(1e-3, 10.0)
    gain = st.floats(1e-3, 10.0)
    kind = st.sampled_from(["log_barrier", "paper"])
    return st.builds(Potential, kind, d, gain)


@pytest.mark.parametrize("p", POTENTIALS, ids=IDS)
def test_potential_value_blows_up_as_beta_goes_to_zero(p: Potential) -> None:
    cut = _cutoff(p)
    betas = cut * np.logspace(-1, -300, 300)
    v = p.value(betas)
    assert np.all(np.isfinite(v))
    assert np.all(np.diff(v) > 0), "V must grow as β falls towards 0"
    # log_barrier grows like k ln(1/β), paper like 1/β: both pass any bound
    assert v[-1] > 100.0 * v[0] > 0.0
    assert np.isposinf(p.value(np.array([0.0]))[0])
    assert np.isneginf(p.rho(np.array([0.0]))[0])


@pytest.mark.parametrize("p", POTENTIALS, ids=IDS)
def test_potential_zero_beyond_cutoff(p: Potential) -> None:
    cut = _cutoff(p)
    betas = cut * np.array([1.0, 1.0 + 1e-12, 1.5, 3.0, 10.0, 1e6])
    assert np.array_equal(p.value(betas), np.zeros_like(betas))
    assert np.array_equal(p.rho(betas), np.zeros_like(betas))
    # and nonzero just inside: the cut-off is where the test says it is
    inside = cut * np.array([0.5, 0.9])
    assert np.all(p.value(inside) > 0)
    assert np.all(p.rho(inside) < 0)


@pytest.mark.parametrize("p", POTENTIALS, ids=IDS)
def test_potential_c1_at_cutoff(p: Potential) -> None:
    cut = _cutoff(p)
    eps = 1e-6
    just_inside = np.array([cut * (1.0 - eps)])
    at = np.array([cut])
    # ρ' at the cut-off sets the scale: ρ(cut (1 − ε)) ≈ −ρ'(cut) ε cut, V ≈ ρ'(cut) (ε cut)² / 2.
    rho_slope = abs(float(p.rho_prime(np.array([cut * 0.999]))[0]))
    assert abs(p.rho(just_inside)[0] - p.rho(at)[0]) <= 2.0 * rho_slope * eps * cut
    assert abs(p.value(just_inside)[0] - p.value(at)[0]) <= rho_slope * (eps * cut) ** 2
    # V itself is not trivially small there: half-way in it is far above that bound
    assert p.value(np.array([cut * 0.5]))[0] > 1e3 * rho_slope * (eps * cut) ** 2


@given(p=_potentials(), frac=st.floats(1e-3, 0.95))
def test_potential_rho_equals_finite_difference_of_value(p: Potential, frac: float) -> None:
    beta = frac * _cutoff(p)
    h = 1e-6 * beta
    fd = (p.value(np.array([beta + h]))[0] - p.value(np.array([beta - h]))[0]) / (2.0 * h)
    rho = p.rho(np.array([beta]))[0]
    assert rho == pytest.approx(fd, rel=1e-5)


@given(d=st.floats(1e-3, 10.0), k=st.floats(1e-3, 10.0), frac=st.floats(1e-12, 5.0))
def test_log_barrier_rho_bounded_by_k_over_beta(d: float, k: float, frac: float) -> None:
    beta = frac * d * d
    rho = Potential("log_barrier", d, k).rho(np.array([beta]))[0]
    assert abs(rho) <= (k / beta) * (1.0 + 1e-12)


@given(p=_potentials(), frac=st.floats(1e-9, 1.0, exclude_max=True))
def test_potential_rho_nonpositive_inside(p: Potential, frac: float) -> None:
    rho = p.rho(np.array([frac * _cutoff(p)]))[0]
    assert rho <= 0.0
    assert p.value(np.array([frac * _cutoff(p)]))[0] >= 0.0


@pytest.mark.parametrize(
    ("d", "h"), [(1.0, 1.0), (float(np.sqrt(1e-5)), 1.0), (0.5, 3.0), (2.0, 0.25)]
)
def test_paper_a_formula(d: float, h: float) -> None:
    assert paper_a(d, h) == pytest.approx(4.0 * h * d**6 / 27.0, rel=1e-15)
    # a is what makes the unclipped a / (β (d² − β)²) − h vanish at d²/3
    cut = d * d / 3.0
    assert paper_a(d, h) / (cut * (d * d - cut) ** 2) - h == pytest.approx(0.0, abs=1e-12 * h)


def test_paper_a_at_paper_scale() -> None:
    assert paper_a(float(np.sqrt(1e-5)), 1.0) == pytest.approx(4.0 / 27.0 * 1e-15, rel=1e-12)


@pytest.mark.parametrize("p", POTENTIALS, ids=IDS)
def test_potential_keeps_shape(p: Potential) -> None:
    beta = np.full((3, 4), 0.1 * _cutoff(p))
    assert p.value(beta).shape == (3, 4)
    assert p.rho(beta).shape == (3, 4)
    assert np.all(p.value(beta) == p.value(np.array([0.1 * _cutoff(p)]))[0])
