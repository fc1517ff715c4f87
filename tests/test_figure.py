"""figure.png (observer/figure.py, zswarm plot): a PNG of the expected size that is not blank,
drawn from the run's own files, whose series are the report's numbers; the hint when
matplotlib is missing; a clear error for a folder that is not a run's."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from support import SCENARIOS, Zswarm

from observer import figure


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def _axis(fig: object, title: str) -> object:
    found = [ax for ax in fig.axes if ax.get_title() == title]  # type: ignore[attr-defined]
    assert len(found) == 1, title
    return found[0]


@pytest.fixture(scope="module")
def fig2_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("fig2")
    z = Zswarm()
    try:
        r = z.run("simulate", str(SCENARIOS / "fig2.toml"), "--out", str(out))
    finally:
        z.close()
    assert r.returncode == 0, r.stdout + r.stderr
    return out, r.stdout


def test_simulate_draws_a_png_of_the_expected_size_that_is_not_blank(
    fig2_run: tuple[Path, str],
) -> None:
    out, stdout = fig2_run
    png = out / "figure.png"
    assert f"figure: {png}" in stdout
    width, height = _png_size(png)
    assert (width, height) == (
        int(figure.FIGURE_INCHES[0] * figure.FIGURE_DPI),
        int(figure.FIGURE_INCHES[1] * figure.FIGURE_DPI),
    )
    pixels = imread(png)[..., :3]
    assert pixels.shape == (height, width, 3)
    white = np.all(pixels > 0.98, axis=2)
    assert 0.05 < 1 - white.mean() < 0.6  # drawn on, not a solid fill
    colors = {tuple(c) for c in np.round(pixels.reshape(-1, 3)[::97], 2).tolist()}
    assert len(colors) > 50


def test_the_figure_draws_the_reports_numbers(fig2_run: tuple[Path, str]) -> None:
    out, _ = fig2_run
    report = json.loads((out / "report.json").read_text())
    fig = figure.figure(out)
    v = _axis(fig, "V(t)").get_lines()[0].get_ydata()  # type: ignore[attr-defined]
    assert v[0] == pytest.approx(report["V0"], rel=1e-12)
    assert v[-1] == pytest.approx(report["V_final"], rel=1e-12)
    d_ax = _axis(fig, "minimum pair distance [m]")
    dmin, limit = d_ax.get_lines()  # type: ignore[attr-defined]
    assert min(dmin.get_ydata()) == pytest.approx(report["min_distance"], rel=1e-12)
    assert set(limit.get_ydata()) == {report["checks"]["collision_free"]["limit"]}
    with np.load(out / "trajectory.npz") as z:
        t, speed, q = z["t"], z["max_speed"], z["q"]
    s_line = _axis(fig, "maximum speed [m/s]").get_lines()[0]  # type: ignore[attr-defined]
    assert np.array_equal(s_line.get_xdata(), t)
    assert np.array_equal(s_line.get_ydata(), speed)
    texts = {t.get_text() for ax in fig.axes for t in ax.texts}  # type: ignore[attr-defined]
    assert {"L-i", "L-d"} <= texts  # fig2 has a leader
    start = _axis(fig, "initial positions and communication graph")
    assert np.array_equal(start.collections[1].get_offsets(), q[0])  # type: ignore[attr-defined]
    paths = next(ax for ax in fig.axes if ax.get_title().startswith("trajectories"))
    segments = paths.collections[0].get_segments()  # type: ignore[attr-defined]
    assert len(segments) == q.shape[1]  # one path per agent
    for i, seg in enumerate(segments):  # from the start to the end
        assert np.array_equal(seg[0], q[0, i])
        assert np.array_equal(seg[-1], q[-1, i])
        assert len(seg) <= figure.MAX_POINTS + 1


@pytest.mark.e2e
def test_plot_writes_where_asked_and_unicycles_get_their_headings(
    zswarm: Zswarm, tmp_path: Path
) -> None:
    out = tmp_path / "fig3"
    r = zswarm.run("simulate", str(SCENARIOS / "fig3.toml"), "--out", str(out), "--no-figure")
    assert r.returncode == 0, r.stderr
    assert not (out / "figure.png").exists()
    assert "figure:" not in r.stdout
    r = zswarm.run("plot", str(out), "--out", str(tmp_path / "mine.png"))
    assert r.returncode == 0, r.stderr
    assert _png_size(tmp_path / "mine.png") == (1200, 900)
    from matplotlib.quiver import Quiver

    fig = figure.figure(out)
    arrows = [sum(isinstance(c, Quiver) for c in ax.collections) for ax in fig.axes[:2]]
    assert arrows == [1, 2]  # headings at the start; at start and end


@pytest.mark.e2e
def test_plot_refuses_a_folder_that_is_not_a_run(zswarm: Zswarm, tmp_path: Path) -> None:
    r = zswarm.run("plot", str(tmp_path))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "trajectory.npz not found" in lines[0]


@pytest.mark.e2e
def test_without_matplotlib_a_run_says_how_to_get_the_figure(
    zswarm: Zswarm, tmp_path: Path
) -> None:
    blocker = tmp_path / "blocked" / "matplotlib"  # an import of it fails
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('matplotlib blocked by the test')\n")
    env = {"PYTHONPATH": str(blocker.parent)}
    out = tmp_path / "run"
    r = zswarm.run("simulate", str(SCENARIOS / "fig1.toml"), "--out", str(out), env=env)
    assert r.returncode == 0, r.stderr
    assert f"figure: pip install 'zswarm[plot]' (matplotlib), then: zswarm plot {out}" in r.stdout
    assert not (out / "figure.png").exists()
    r = zswarm.run("plot", str(out), env=env)
    assert r.returncode == 2
    assert "plot needs matplotlib" in r.stderr


def test_the_recording_opens_on_the_figures_layout(fig2_run: tuple[Path, str]) -> None:
    """run.rrd carries a blueprint: the swarm view and the figure's three series."""
    import rerun as rr

    reader = rr.chunk.RrdReader(str(fig2_run[0] / "run.rrd"))
    (blueprint,) = reader.blueprints()
    views = {}
    for chunk in reader.stream(store=blueprint).to_chunks():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in batch.schema.names:
            name = batch.column("ViewBlueprint:display_name").to_pylist()[0][0]
            views[name] = batch.column("ViewBlueprint:space_origin").to_pylist()[0][0]
    assert views == {
        "swarm": "/world",
        "V": "/metrics/V",
        "min distance [m]": "/metrics/min_distance",
        "max speed [m/s]": "/metrics/max_speed",
    }


@pytest.mark.e2e
def test_a_run_dir_without_ticks_or_series_gets_a_one_line_reason(
    fig2_run: tuple[Path, str], tmp_path: Path, zswarm: Zswarm
) -> None:
    src, _ = fig2_run
    with np.load(src / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    for case, change, says in [
        (
            "empty",
            {k: v[:0] for k, v in arrays.items() if k in ("t", "q", "theta")},
            "no ticks recorded",
        ),
        ("old", None, "has no V, min_distance, max_speed series"),
    ]:
        run = tmp_path / case
        run.mkdir()
        (run / "report.json").write_text((src / "report.json").read_text())
        kept = (
            {**arrays, **change}
            if change is not None
            else {k: v for k, v in arrays.items() if k not in ("V", "min_distance", "max_speed")}
        )
        np.savez(run / "trajectory.npz", **kept)
        with pytest.raises(ValueError, match=says):
            figure.figure(run)
        r = zswarm.run("plot", str(run))
        assert r.returncode == 2
        assert len(r.stderr.strip().splitlines()) == 1
        assert says in r.stderr
    r = zswarm.run("plot", str(src), "--out", str(tmp_path / "no" / "such" / "dir" / "f.png"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"zswarm: plot: cannot write {tmp_path / 'no' / 'such' / 'dir' / 'f.png'}: "
        "No such file or directory"
    ]
