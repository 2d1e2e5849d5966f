"""`workcell cspace` end to end, through the installed console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from cell.cspace import blocked_units
from cell.grid import JointGrid
from cell.scene import load_scene

SCENE = Path(__file__).resolve().parents[2] / "scenes" / "fig4_5_upright_cylinder.toml"
WORKCELL = Path(sys.executable).with_name("workcell")


def test_console_script_writes_the_array(tmp_path: Path) -> None:
    out = tmp_path / "blocked.npy"
    run = subprocess.run(
        [
            str(WORKCELL),
            "cspace",
            "--scene",
            str(SCENE),
            "--step",
            "10",
            "--out",
            str(out),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    result = json.loads(run.stdout)
    blocked = np.load(out)
    grid = JointGrid(10.0)
    assert blocked.shape == grid.shape == tuple(result["shape"]) and blocked.dtype == bool
    np.testing.assert_array_equal(blocked, blocked_units(load_scene(SCENE).obstacles, grid))
    assert result["blocked"] == int(blocked.sum()) > 0 and result["method"] == "exact"
    assert result["time_s"] > 0


def test_methods_and_static(
    capsys: object, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WORKCELL_CACHE", str(tmp_path))
    counts = {}
    for method in ("exact", "slices", "spheres"):
        assert (
            main(["cspace", "--scene", str(SCENE), "--step", "10", "--method", method, "--json"])
            == 0
        )
        counts[method] = json.loads(capsys.readouterr().out)["blocked"]  # type: ignore[attr-defined]
    assert counts["exact"] < counts["spheres"] and counts["exact"] < counts["slices"]
    assert main(["cspace", "--scene", str(SCENE), "--step", "10", "--static"]) == 0
    text = capsys.readouterr().out  # type: ignore[attr-defined]
    assert "units BLOCKED" in text and int(text.split()[0]) > counts["exact"]
    assert list(tmp_path.glob("static-*.npy"))


def test_bad_input_is_a_clear_error(tmp_path: Path, capsys: object) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[obstacle]]\nshape = "cylinder"\ncentre = [0, 300]\n')
    assert main(["cspace", "--scene", str(bad)]) == 2
    assert "missing field 'diameter'" in capsys.readouterr().err  # type: ignore[attr-defined]
    assert main(["cspace", "--scene", str(SCENE), "--step", "7"]) == 2
    assert "does not divide" in capsys.readouterr().err  # type: ignore[attr-defined]
    assert main(["cspace", "--scene", str(tmp_path / "missing.toml")]) == 2
