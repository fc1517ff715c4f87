"""The rerun recording read back: positions as logged, and metrics that agree with values
recomputed from the logged positions (streamed by the observer, or in one batch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from support import SCENARIOS

from observer.recorder import Recorder
from observer.report import lyapunov_series, min_distance_series, speed_series
from swarm import metrics
from swarm.scenario import load_scenario
from world.sim import simulate


def _entity_table(path: Path, entity: str, index: str = "sim_time") -> pa.Table:
    chunks = (
        rr.chunk.RrdReader(str(path))
        .stream()
        .filter(content=entity, is_static=False, has_timeline=index)
        .to_chunks()
    )
    return pa.concat_tables(
        [pa.Table.from_batches([c.to_record_batch()]) for c in chunks], promote_options="default"
    ).sort_by(index)


def _positions(path: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    tbl = _entity_table(path, "/world/agents")
    q = (
        tbl.column("Points2D:positions")
        .combine_chunks()
        .flatten()
        .flatten()
        .to_numpy(zero_copy_only=False)
        .reshape(len(tbl), n, 2)
    )
    t = tbl.column("sim_time").cast(pa.int64()).to_numpy() / 1e9
    return t, q


def _series(path: Path, name: str) -> np.ndarray:
    tbl = _entity_table(path, f"/metrics/{name}")
    return tbl.column("Scalars:scalars").combine_chunks().flatten().to_numpy()


@pytest.mark.parametrize("how", ["batch", "streamed"])
def test_recording_metrics_agree_with_logged_positions(tmp_path: Path, how: str) -> None:
    sc = load_scenario(SCENARIOS / "fig1.toml").with_run(duration=1.0)
    traj = simulate(sc)
    path = tmp_path / "run.rrd"
    rec = Recorder(sc, path)
    dmin, v, speed = min_distance_series(traj), lyapunov_series(sc, traj), speed_series(traj)
    if how == "batch":
        rec.log_batch(traj, dmin, v, speed)
    else:  # as the observer sends them: in batches
        for lo in range(0, traj.ticks, 7):
            sl = slice(lo, lo + 7)
            rec.log_ticks(
                np.arange(traj.ticks)[sl], traj.t[sl], traj.q[sl], dmin[sl], v[sl], speed[sl]
            )
    rec.close()

    t, q = _positions(path, sc.n)
    assert len(t) == traj.ticks
    np.testing.assert_allclose(t, traj.t, atol=1e-9)
    np.testing.assert_array_equal(q, traj.q.astype(np.float32))  # rerun stores float32
    logged_dmin = _series(path, "min_distance")
    recomputed = np.array([metrics.min_pair_distance(x.astype(np.float64)) for x in q])
    np.testing.assert_allclose(logged_dmin, recomputed, rtol=1e-5)
    logged_v = _series(path, "V")
    np.testing.assert_allclose(
        logged_v,
        [metrics.lyapunov(x.astype(np.float64), sc.edges, sc.potential) for x in q],
        rtol=1e-4,
    )
    assert np.all(np.diff(logged_v) <= 1e-9 * logged_v[0])
