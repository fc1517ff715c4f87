"""The verdict's convergence check (observer.report, pure): judged on the final positions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from support import SCENARIOS

from observer.checks import CHECKS, Check, Judged
from observer.report import Series, build_report, speed_series
from swarm import metrics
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
        ran,
        q=np.broadcast_to(ran.q[0], ran.q.shape).copy(),
        u=np.zeros_like(ran.u),
        alive=np.zeros_like(ran.alive),
    )
    report = build_report(sc, held, "lockstep", wall_s=0.0)
    assert speed_series(held).max() == 0.0
    assert report["checks"]["lyapunov_nonincreasing"]["passed"]
    assert not report["checks"]["converged"]["passed"]
    assert report["checks"]["converged"]["value"] > 100 * sc.checks.converged_speed
    assert not report["passed"]


def test_a_robot_held_for_a_stale_pose_at_the_end_is_not_judged_converged_the_others_are() -> None:
    """A bridge's robot that stopped reporting is held at its last pose: a fixed body for the
    others. The check judges the others' residual and names the held one."""
    sc = load_scenario(FIG1)
    ran = simulate(sc)
    moved = ran.q.copy()
    moved[-1, 3] += (0.3, 0.0)  # robot 3 away from its equilibrium place
    resid = metrics.equilibrium_residual(moved[-1], sc.edges, sc.potential)
    others = [j for j in range(sc.n) if j != 3]
    assert resid[3] > resid[others].max()
    report = build_report(sc, dataclasses.replace(ran, q=moved), "realtime", wall_s=0.0)
    assert report["held_at_end"] == []
    assert report["checks"]["converged"]["value"] == resid.max()
    stale = np.zeros_like(ran.alive)
    stale[-1, 3] = True
    report = build_report(
        sc, dataclasses.replace(ran, q=moved, stale=stale), "realtime", wall_s=0.0
    )
    assert report["held_at_end"] == [3]
    assert report["checks"]["converged"]["value"] == resid[others].max()


def test_a_swarm_all_held_for_stale_poses_at_the_end_has_not_converged() -> None:
    """Every pose source lost (motion capture down): nobody is left to judge, so the check
    fails instead of passing on an empty set."""
    sc = load_scenario(FIG1)
    ran = simulate(sc)
    stale = np.zeros_like(ran.alive)
    stale[-1] = True
    report = build_report(sc, dataclasses.replace(ran, stale=stale), "realtime", wall_s=0.0)
    assert report["held_at_end"] == list(range(sc.n))
    assert not report["checks"]["converged"]["passed"]
    assert not report["passed"]


def test_every_check_is_a_function_that_says_when_it_applies() -> None:
    """observer.checks: each returns a typed Check, or None where it does not apply; the
    report holds exactly those that applied, in CHECKS' order."""
    for name, absent in (
        ("fig1", {"in_arena"}),
        ("fig3", {"in_arena", "center_fixed"}),
        ("fig1-bases", set()),  # an arena: every check applies
    ):
        sc = load_scenario(SCENARIOS / f"{name}.toml").with_run(duration=1.0)
        traj = simulate(sc)
        report = build_report(sc, traj, "batch", wall_s=0.0)
        series = Series.of(sc, traj)
        judged = Judged(sc, traj, series.dmin, series.v, lockstep=True)
        got = {f.__name__: f(judged) for f in CHECKS}
        assert {k for k, c in got.items() if c is None} == absent, name
        assert all(isinstance(c, Check) for c in got.values() if c is not None)
        applied = [k for k in got if got[k] is not None]
        kept = [k for k in applied if k in report["checks"]]  # (the filter drops the law's)
        assert kept == applied or name == "fig1-bases", name
        assert list(report["checks"])[: len(kept)] == kept, name
        for k in kept:
            if name != "fig1-bases" or k != "converged":  # (the filter's: at rest)
                assert report["checks"][k] == got[k].as_dict(), (name, k)  # type: ignore[union-attr]
