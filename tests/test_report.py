"""The verdict's convergence check (observer.report, pure): judged on the final positions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from observer.report import build_report, speed_series
from swarm.scenario import load_scenario
from world.sim import simulate

FIG1 = Path(__file__).resolve().parents[1] / "scenarios" / "fig1.toml"


def test_converged_is_the_laws_residual_which_equals_the_final_speed_of_a_live_swarm() -> None:
    sc = load_scenario(FIG1)
    traj = simulate(sc)
    report = build_report(sc, traj, "batch", wall_s=0.0)
    check = report["checks"]["converged"]
    assert check["passed"], check
    assert check["measure"] == "max |f_i| at the end"
    # single integrator, every robot live and unsaturated: ‖f_i‖ is the command's ‖u_i‖
    assert abs(check["value"] - speed_series(traj)[-1]) <= 1e-12


def test_a_swarm_held_still_from_the_start_has_not_converged() -> None:
    """Every robot's token gone at tick 0 (lockstep holds them): no command ever, max |u| = 0,
    V constant, no collision; the positions are far from an equilibrium, so: not converged."""
    sc = load_scenario(FIG1)
    ran = simulate(sc)
    held = dataclasses.replace(
        ran, q=np.broadcast_to(ran.q[0], ran.q.shape).copy(), u=np.zeros_like(ran.u),
        alive=np.zeros_like(ran.alive))
    report = build_report(sc, held, "lockstep", wall_s=0.0)
    assert speed_series(held).max() == 0.0
    assert report["checks"]["lyapunov_nonincreasing"]["passed"]
    assert not report["checks"]["converged"]["passed"]
    assert report["checks"]["converged"]["value"] > 100 * sc.checks.converged_speed
    assert not report["passed"]
