"""End-to-end runs of unicycle swarms (paper section V, Fig. 3): body-frame (v, ω) commands,
the exact-arc world, and the same numbers as the batch simulator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from support import ROOT, SCENARIOS, SharedRun, Zswarm, read_report

pytestmark = pytest.mark.e2e

FIG3 = str(SCENARIOS / "fig3.toml")


def test_fig3_lockstep_equals_simulate_and_passes(
    zswarm: Zswarm, tmp_path: Path, namespace: str
) -> None:
    batch, out = tmp_path / "batch", tmp_path / "run"
    assert zswarm.run("simulate", FIG3, "--out", str(batch)).returncode == 0
    r = zswarm.run("run", FIG3, "--out", str(out), "--namespace", namespace)
    assert r.returncode == 0, r.stdout + r.stderr
    report = read_report(out)
    for name in ("collision_free", "converged", "lyapunov_nonincreasing", "size_bound"):
        assert report["checks"][name]["passed"], name
    run, sim = np.load(out / "trajectory.npz"), np.load(batch / "trajectory.npz")
    assert run["q"].shape == sim["q"].shape
    assert np.abs(run["q"] - sim["q"]).max() <= 1e-9
    assert np.abs(run["theta"] - sim["theta"]).max() <= 1e-9
    assert np.abs(run["u"] - sim["u"]).max() <= 1e-9
    assert np.abs(run["theta"]).max() <= math.pi
    # the commands are (v, ω): some robots turned and some drove backwards
    assert (np.abs(run["u"][:, :, 1]) > 0.1).any()
    assert (run["u"][:, :, 0] < 0).any()


def test_fig3_realtime_converges_without_collision(fig3_realtime: SharedRun) -> None:
    """The run the bridge test compares with (conftest.SharedRun: made once)."""
    r = fig3_realtime.result()
    assert r.returncode == 0, r.stdout + r.stderr
    report = read_report(fig3_realtime.out)
    assert report["checks"]["collision_free"]["passed"]
    assert report["checks"]["converged"]["passed"]


def test_unicycle_leader_scenario_passes(zswarm: Zswarm, tmp_path: Path, namespace: str) -> None:
    scenario = str(ROOT / "tests" / "data" / "unicycle_leader.toml")
    batch, out = tmp_path / "batch", tmp_path / "run"
    assert zswarm.run("simulate", scenario, "--out", str(batch)).returncode == 0
    r = zswarm.run("run", scenario, "--out", str(out), "--namespace", namespace)
    assert r.returncode == 0, r.stdout + r.stderr
    report = read_report(out)
    assert report["checks"]["leader_at_goal"]["passed"]
    assert report["checks"]["aggregated"]["passed"]
    run, sim = np.load(out / "trajectory.npz"), np.load(batch / "trajectory.npz")
    assert np.abs(run["q"] - sim["q"]).max() <= 1e-9
