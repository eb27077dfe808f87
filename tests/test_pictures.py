"""``scand.pictures`` and ``scand map``: the pictures are drawn, and drawn from the data.

The pixel tests render hand-made maps with known regions and read the saved PNG back: the
forbidden block must come out black, the best cells white, the plan line in its colour where
the plan is; the CLI tests run ``scand map`` in process on a real toolpath and plan.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from scand import patterns, pictures
from scand.cell import default_cell
from scand.cli import main
from scand.kinematics import flange_targets
from scand.maps import evaluate
from scand.planning.planfile import read_plan
from scand.toolpath import write_toolpath

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- helpers


def _axes(fig: Figure, label: str) -> Axes:
    return next(ax for ax in fig.axes if ax.get_label() == label)


def _read_png(path: Path) -> np.ndarray:
    """The picture as RGB floats 0..1, ``(height, width, 3)``; checks it is a sound PNG."""
    assert path.exists()
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    img = mpimg.imread(path)
    assert img.ndim == 3
    assert img.shape[2] in (3, 4)
    return np.asarray(img[:, :, :3], dtype=float)


def _pixel(img: np.ndarray, ax: Axes, x: float, y: float) -> np.ndarray:
    """The RGB of data point (x, y) of ``ax`` in the saved picture (saved at the figure's
    dpi, no crop: display pixels are picture pixels, y flipped)."""
    px, py = ax.transData.transform((x, y))
    row, col = round(img.shape[0] - py), round(px)
    return img[row, col]


def _patch(img: np.ndarray, ax: Axes, x: float, y: float, r: int = 2) -> np.ndarray:
    """The pixels within ``r`` of data point (x, y): ``(n, 3)``."""
    px, py = ax.transData.transform((x, y))
    row, col = round(img.shape[0] - py), round(px)
    return img[row - r:row + r + 1, col - r:col + r + 1].reshape(-1, 3)


def _hand_made_map() -> tuple[np.ndarray, np.ndarray]:
    """36 angles (10° rows: row i is −180 + 10·i) × 40 steps: f = 0.5 everywhere except a
    forbidden block (θ −90..−10°, steps 10..19) and a best block (f = 1, θ 20..60°,
    steps 25..34)."""
    f = np.full((36, 40), 0.5)
    f[9:18, 10:20] = 0.0  # rows 9..17: θ = −90 .. −10
    f[20:25, 25:35] = 1.0  # rows 20..24: θ = 20 .. 60
    return f, f > 0.0


def _trace(theta: np.ndarray, delay: np.ndarray | None = None) -> pictures.PlanTrace:
    n = theta.size
    omega = np.gradient(theta) / 0.1
    return pictures.PlanTrace(
        theta=theta, omega=omega, alpha=np.zeros(n),
        delay=np.zeros(n) if delay is None else delay, reachable=np.ones(n, dtype=bool),
        omega_max=30.0, alpha_max=20.0, dt=0.1, label="test path",
        cost={"aw": 1.0, "adv": 2.0, "delay": 0.0, "total": 3.0})


# --------------------------------------------------------------------------- pure helpers


def test_wrap_path_breaks_at_the_seam_and_never_crosses_the_picture() -> None:
    x, y = pictures.wrap_path(np.arange(4.0), np.array([170.0, 190.0, 200.0, 170.0]))
    # Up through +180 between steps 0 and 1 (halfway), down again between 2 and 3.
    assert np.count_nonzero(np.isnan(y)) == 2
    i = int(np.flatnonzero(np.isnan(y))[0])
    assert (x[i - 1], y[i - 1]) == (0.5, 180.0)
    assert (x[i + 1], y[i + 1]) == (0.5, -180.0)
    finite = np.isfinite(y[:-1]) & np.isfinite(y[1:])
    assert np.all(np.abs(np.diff(y))[finite] <= 30.0 + 1e-9)
    assert np.all((y[np.isfinite(y)] >= -180.0) & (y[np.isfinite(y)] <= 180.0))
    # Two whole turns in one (long, delayed) segment: two breaks, all on the edges.
    _, y2 = pictures.wrap_path(np.array([0.0, 1.0]), np.array([0.0, -720.0]))
    assert np.count_nonzero(np.isnan(y2)) == 2
    assert y2[0] == 0.0
    assert y2[-1] == 0.0
    # A path that stays inside has no break.
    _, y3 = pictures.wrap_path(np.arange(3.0), np.array([-10.0, 0.0, 10.0]))
    assert not np.any(np.isnan(y3))


def test_reachable_intervals() -> None:
    th = np.arange(-180.0, 181.0, 10.0)
    ok = (th >= -80) & (th <= -30) | (th >= 170) | (th <= -170)
    assert pictures.reachable_intervals(th, ok) == [(-180.0, -170.0), (-80.0, -30.0),
                                                    (170.0, 180.0)]
    assert pictures.reachable_intervals(th, np.zeros_like(ok)) == []


def test_plan_trace_checks_its_arrays() -> None:
    with pytest.raises(ValueError, match="omega"):
        pictures.PlanTrace(theta=np.zeros(3), omega=np.zeros(2), alpha=np.zeros(3),
                           delay=np.zeros(3), reachable=np.ones(3, bool), omega_max=30.0,
                           alpha_max=20.0, dt=0.1)
    with pytest.raises(ValueError, match="steps"):
        pictures.map_figure(np.ones((36, 5)), plan=_trace(np.zeros(4)))


# --------------------------------------------------------------------------- pixels


def test_planar_and_cylindrical_pixels_follow_the_map(tmp_path: Path) -> None:
    f, valid = _hand_made_map()
    theta = np.full(40, 120.0 + 360.0)  # a turn up: drawn wrapped, at 120°
    fig = pictures.map_figure(f, valid=valid, plan=_trace(theta), title="hand-made map")
    path = pictures.save_figure(fig, tmp_path / "map.png", dpi=fig.dpi)
    img = _read_png(path)
    assert img.shape[0] > 500
    assert img.shape[1] > 900

    ax = _axes(fig, "planar")
    black = _patch(img, ax, 14.5, -50.0)  # inside the forbidden block
    assert black.max() < 0.08
    white = _patch(img, ax, 30.0, 40.0)  # inside the f = 1 block
    assert white.min() > 0.92
    mid = _pixel(img, ax, 5.0, -150.0)  # f = 0.5: a middle gray, neither black nor white
    assert 0.35 < mid.mean() < 0.85
    assert np.ptp(mid) < 0.02  # gray: R = G = B
    red = np.array(to_rgb(pictures.PLAN_COLOR))
    on_line = _patch(img, ax, 5.0, 120.0, r=1)
    assert np.min(np.abs(on_line - red).sum(axis=1)) < 0.15
    off_line = _pixel(img, ax, 5.0, 100.0)
    assert np.ptp(off_line) < 0.02  # no red 20° away from the path

    cyl = _axes(fig, "cylindrical")
    r0 = max(1.0, 0.3 * 40)
    assert _patch(img, cyl, math.radians(-50.0), r0 + 14.5).max() < 0.08
    assert _patch(img, cyl, math.radians(40.0), r0 + 30.0).min() > 0.92
    on_circle = _patch(img, cyl, math.radians(120.0), r0 + 5.0, r=1)
    assert np.min(np.abs(on_circle - red).sum(axis=1)) < 0.15

    # Seen from above the table: 0° to the right of the axis, +90° above it.
    centre = cyl.transData.transform((0.0, 0.0))
    right = cyl.transData.transform((0.0, r0 + 20.0)) - centre
    up = cyl.transData.transform((math.pi / 2.0, r0 + 20.0)) - centre
    assert right[0] > 50.0
    assert abs(right[1]) < 1.0
    assert up[1] > 50.0
    assert abs(up[0]) < 1.0

    for label in ("omega", "alpha", "summary"):
        _axes(fig, label)  # the panels under the map exist


def test_binary_map_is_black_and_white(tmp_path: Path) -> None:
    f, valid = _hand_made_map()
    f[valid] = 0.05  # low but allowed: white on M_B
    fig = pictures.map_figure(f, valid=valid, binary=True)
    img = _read_png(pictures.save_figure(fig, tmp_path / "binary.png", dpi=fig.dpi))
    ax = _axes(fig, "planar")
    assert _patch(img, ax, 14.5, -50.0).max() < 0.08
    assert _patch(img, ax, 5.0, -150.0).min() > 0.95
    assert _patch(img, ax, 30.0, 40.0).min() > 0.95


def test_grayscale_keeps_black_for_the_forbidden(tmp_path: Path) -> None:
    """An allowed cell with a tiny f is dark gray, distinct from a forbidden (black) one."""
    f, valid = _hand_made_map()
    f[0:5, 0:10] = 1e-4
    fig = pictures.map_figure(f, valid=valid)
    img = _read_png(pictures.save_figure(fig, tmp_path / "low.png", dpi=fig.dpi))
    ax = _axes(fig, "planar")
    low = _pixel(img, ax, 5.0, -160.0).mean()
    assert 0.12 < low < 0.4
    assert _pixel(img, ax, 14.5, -50.0).mean() < 0.05


def test_delayed_steps_are_marked(tmp_path: Path) -> None:
    f, valid = _hand_made_map()
    delay = np.zeros(40)
    delay[[3, 30]] = 0.5
    fig = pictures.map_figure(f, valid=valid, plan=_trace(np.full(40, -150.0), delay))
    ax = _axes(fig, "planar")
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "delayed step (2)" in legend
    img = _read_png(pictures.save_figure(fig, tmp_path / "delay.png", dpi=fig.dpi))
    yellow = np.array(to_rgb(pictures.DELAY_COLOR))
    near = _patch(img, ax, 30.0, -150.0, r=4)
    assert np.min(np.abs(near - yellow).sum(axis=1)) < 0.2


# --------------------------------------------------------------------------- Fig. 6d


def test_column_figure_of_the_hold_pattern_has_zero_and_an_interior_maximum() -> None:
    cell = default_cell()
    theta = pictures.column_angles(1.0)
    v = evaluate(cell, np.radians(theta), flange_targets(cell.arm, patterns.generate(
        "hold", steps=1)))
    fig = pictures.column_figure(theta, v.f[:, 0], f_joints=v.f_joints[:, 0],
                                 obstacle=v.obstacle[:, 0], singularity=v.singularity[:, 0],
                                 valid=v.valid[:, 0], mark_deg=400.0)
    ax = _axes(fig, "column")
    f_line = next(line for line in ax.get_lines() if line.get_label().startswith("f ="))
    y = np.asarray(f_line.get_ydata(), dtype=float)
    assert np.any(y == 0.0)  # out of range on part of the circle
    i = int(np.argmax(y))
    assert 0 < i < y.size - 1
    assert y[i] > y[i - 1]
    assert y[i] > y[i + 1]
    labels = [line.get_label() for line in ax.get_lines()]
    assert any(lab.endswith("θ = 40.0°") for lab in labels)  # 400° is drawn at 40°
    assert len(pictures.reachable_intervals(theta, v.valid[:, 0])) == 2


# --------------------------------------------------------------------------- the CLI


@pytest.fixture(scope="module")
def cylinder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 60-step cylindrical toolpath and its rotate_oor plan (made by ``scand plan``)."""
    d = tmp_path_factory.mktemp("cylinder")
    path = d / "cyl.jsonl"
    write_toolpath(path, patterns.to_locations(patterns.generate("cylindrical", steps=60)))
    plan = d / "plan.json"
    assert main(["plan", str(path), "--planner", "rotate_oor", "-o", str(plan)]) == 0
    return path, plan


def test_cli_map_with_a_plan(cylinder: tuple[Path, Path], tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    path, plan = cylinder
    capsys.readouterr()
    out = tmp_path / "map.png"
    assert main(["map", str(path), "--plan", str(plan), "-o", str(out)]) == 0
    assert "60 steps × 360 angles" in capsys.readouterr().out
    img = _read_png(out)
    assert 700 < img.shape[0] < 3000
    assert 1000 < img.shape[1] < 3000
    # The picture is mostly the map: black (forbidden) and gray, and some of the plan's red.
    red = np.array(to_rgb(pictures.PLAN_COLOR))
    assert np.count_nonzero(np.abs(img - red).sum(axis=2) < 0.1) > 100
    assert np.count_nonzero(img.max(axis=2) < 0.02) > 50_000
    assert read_plan(plan).planner == "rotate_oor"


def test_cli_map_plain_and_binary(cylinder: tuple[Path, Path], tmp_path: Path) -> None:
    path, _ = cylinder
    for extra, name in (([], "gray.png"), (["--binary"], "binary.png")):
        out = tmp_path / name
        assert main(["map", str(path), *extra, "-o", str(out), "--dpi", "60"]) == 0
        img = _read_png(out)
        assert img.shape[1] > 500
    svg = tmp_path / "map.svg"
    assert main(["map", str(path), "-o", str(svg)]) == 0
    assert svg.read_text()[:200].lstrip().startswith("<?xml")


def test_cli_column_of_the_hold_pattern(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "hold.jsonl"
    write_toolpath(path, patterns.to_locations(patterns.generate("hold", steps=5)))
    out = tmp_path / "col.png"
    assert main(["map", str(path), "--column", "2", "-o", str(out)]) == 0
    said = capsys.readouterr().out
    assert "column 2: reachable on" in said
    assert "best f" in said
    img = _read_png(out)
    assert img.shape[0] > 400
    assert img.shape[1] > 600


# --------------------------------------------------------------------------- errors


def test_cli_bad_toolpath_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"seq": 0, "xyz": [0, 0, 300], "ypr": [0, 180, 0]}\n'
                   '{"seq": 1, "xyz": [0, 0, NaN], "ypr": [0, 180, 0]}\n')
    out = tmp_path / "m.png"
    assert main(["map", str(bad), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"scand: {bad}:2:")
    assert "\n" not in err
    assert not out.exists()
    assert main(["map", str(tmp_path / "missing.jsonl"), "-o", str(out)]) == 1


def test_cli_plan_of_another_toolpath(cylinder: tuple[Path, Path], tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    _, plan = cylinder
    short = tmp_path / "short.jsonl"
    write_toolpath(short, patterns.to_locations(patterns.generate("hold", steps=7)))
    capsys.readouterr()
    assert main(["map", str(short), "--plan", str(plan), "-o", str(tmp_path / "m.png")]) == 2
    err = capsys.readouterr().err
    assert "60 steps" in err
    assert "7 locations" in err
    not_plan = tmp_path / "x.json"
    not_plan.write_text('{"format": "other"}')
    assert main(["map", str(short), "--plan", str(not_plan), "-o", str(tmp_path / "m.png")]) == 1
    assert "not a plan file" in capsys.readouterr().err


def test_cli_unwritable_output_bad_config_and_usage(cylinder: tuple[Path, Path],
                                                    tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = cylinder
    assert main(["map", str(path), "-o", str(tmp_path / "no" / "such" / "m.png")]) == 1
    assert "no/such/m.png" in capsys.readouterr().err
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[cell]\nomega_max = -1\n")
    assert main(["map", str(path), "--config", str(cfg), "-o", str(tmp_path / "m.png")]) == 78
    assert "omega_max" in capsys.readouterr().err
    assert main(["map", str(path), "--column", "60", "-o", str(tmp_path / "c.png")]) == 2
    assert "0..59" in capsys.readouterr().err
    assert main(["map", str(path), "--column", "3", "--binary", "-o",
                 str(tmp_path / "c.png")]) == 2
    assert main(["map", str(path), "-o", str(tmp_path / "m.unknownformat")]) == 2
