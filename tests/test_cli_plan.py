"""``scand plan`` and ``scand planners`` end to end (in process), with their error paths."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scand.cli import main
from scand.patterns import generate, to_locations
from scand.planning.planfile import decode_plan, verify_plan
from scand.toolpath import read_toolpath, write_toolpath


@pytest.fixture
def toolpath_file(tmp_path: Path) -> Path:
    path = tmp_path / "hold.jsonl"
    write_toolpath(path, to_locations(generate("hold", steps=30)))
    return path


def test_planners_lists_every_builtin(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["planners"])
    out = capsys.readouterr().out
    for name in ("rotate_oor", "local_maxima", "dijkstra", "ray_shooting"):
        assert name in out
    assert "BROKEN" not in out
    assert code == 0


def test_plan_writes_a_verified_plan_file(toolpath_file: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "plan.json"
    code = main(["plan", str(toolpath_file), "--planner", "rotate_oor", "--theta0", "45",
                 "-o", str(out)])
    assert code == 0
    assert "rotate_oor: 30 steps" in capsys.readouterr().out
    doc = decode_plan(out.read_bytes())
    assert doc.planner == "rotate_oor"
    assert doc.initial.theta == 45.0
    assert len(doc.steps) == 30
    poses = read_toolpath(toolpath_file, dt=0.1).poses
    assert verify_plan(doc, poses) == []
    # The eq. 12 pose is reachable at 45°: no delay, every step reachable with joints.
    assert all(s.reachable and s.q is not None for s in doc.steps)
    assert doc.steps[0].delay == 0.0
    raw = json.loads(out.read_text())
    assert raw["cell"]["omega_max"] == 30.0


def test_plan_from_an_unreachable_start_inserts_a_delay(toolpath_file: Path,
                                                        tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    assert main(["plan", str(toolpath_file), "--planner", "rotate_oor", "-o", str(out)]) == 0
    doc = decode_plan(out.read_bytes())
    assert doc.steps[0].delay > 0.0  # θ = 0 is out of range for eq. 12's pose
    assert 28.0 <= abs(doc.steps[0].theta) <= 88.0
    assert verify_plan(doc) == []


def test_plan_stops_at_the_first_bad_line(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"seq": 0, "xyz": [0, 0, 300], "ypr": [0, 180, 0]}\n'
                   '{"seq": 1, "xyz": [0, 0, NaN], "ypr": [0, 180, 0]}\n')
    code = main(["plan", str(bad), "--planner", "rotate_oor", "-o", str(tmp_path / "p.json")])
    assert code == 1
    err = capsys.readouterr().err
    assert f"{bad}:2:" in err
    assert not (tmp_path / "p.json").exists()


def test_plan_unknown_planner_and_bad_arguments(toolpath_file: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "p.json")
    assert main(["plan", str(toolpath_file), "--planner", "nope", "-o", out]) == 2
    assert "unknown planner 'nope'" in capsys.readouterr().err
    assert main(["plan", str(toolpath_file), "--planner", "rotate_oor", "--omega0", "99",
                 "-o", out]) == 2
    assert "--omega0" in capsys.readouterr().err
    assert main(["plan", str(tmp_path / "missing.jsonl"), "-o", out]) == 1


def test_plan_config_error_exits_78(toolpath_file: Path, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[cell]\ndt = -1.0\n")
    code = main(["plan", str(toolpath_file), "--config", str(cfg), "-o",
                 str(tmp_path / "p.json")])
    assert code == 78
    err = capsys.readouterr().err.strip()
    assert "cell.dt" in err
    assert len(err.splitlines()) == 1


def test_plan_theta_is_unwrapped_and_q_continuous(tmp_path: Path) -> None:
    """A cylindrical scan turns the table: plan angles are unwrapped, joints never jump."""
    path = tmp_path / "cyl.jsonl"
    write_toolpath(path, to_locations(generate("cylindrical", steps=120)))
    out = tmp_path / "plan.json"
    assert main(["plan", str(path), "--planner", "rotate_oor", "-o", str(out)]) == 0
    doc = decode_plan(out.read_bytes())
    q = np.array([s.q for s in doc.steps if s.q is not None])
    assert np.all(np.abs(np.diff(q, axis=0)) < 180.0)
    assert verify_plan(doc, read_toolpath(path, dt=0.1).poses) == []
