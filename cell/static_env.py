"""The static environment (§4.2, §4.10, §6.6): transformed once, cached on disk.

By default it is the bench top alone (Z = −225 mm: "a single polyhedron modelling the
floor of the work place", §6.6).  Further convex polyhedra (or any scene obstacle)
may come from a scene-format TOML file.  The BLOCKED array is cached as an ``.npy``
file named by a hash of everything it depends on: the file's content, the grid, the
robot model and `CACHE_VERSION` (bumped when the transform changes); loading it is
one ``np.load``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cell.cspace import blocked_units
from cell.grid import DEFAULT_GRID, JointGrid
from cell.obstacles import HalfSpace, Obstacle
from cell.robot import BENCH_Z_MM, DEFAULT_MODEL, RobotModel
from cell.scene import load_scene

log = logging.getLogger(__name__)

BoolArray = npt.NDArray[np.bool_]

CACHE_VERSION = 1
"""Part of every cache key: bump it when the transform's result may change."""

CACHE_ENV = "WORKCELL_CACHE"


def default_cache_dir() -> Path:
    """``$WORKCELL_CACHE`` if set, else ``~/.cache/workcell``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "workcell"


def static_obstacles(polyhedra_file: Path | None = None) -> list[Obstacle]:
    """The bench top plus the obstacles of the optional file (scene format)."""
    obstacles: list[Obstacle] = [HalfSpace(BENCH_Z_MM)]
    if polyhedra_file is not None:
        obstacles += list(load_scene(polyhedra_file).obstacles)
    return obstacles


def cache_key(grid: JointGrid, model: RobotModel, polyhedra_file: Path | None) -> str:
    """The hash naming a cached static environment."""
    content = Path(polyhedra_file).read_bytes() if polyhedra_file is not None else b""
    meta = json.dumps(
        {
            "version": CACHE_VERSION,
            "bench_z_mm": BENCH_Z_MM,
            "grid": [grid.step_deg, list(grid.lower_deg), list(grid.upper_deg)],
            "model": [model.upper_arm_radius_mm, model.forearm_radius_mm, model.gripper_radius_mm],
        },
        sort_keys=True,
    ).encode()
    return hashlib.sha256(meta + b"\0" + content).hexdigest()[:24]


def _load(path: Path, grid: JointGrid) -> BoolArray | None:
    try:
        blocked = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        log.warning("static environment cache %s unreadable (%s): recomputing", path, err)
        return None
    if blocked.dtype != np.bool_ or blocked.shape != grid.shape:
        log.warning(
            "static environment cache %s has %s %s, grid needs %s: recomputing",
            path,
            blocked.dtype,
            blocked.shape,
            grid.shape,
        )
        return None
    return np.asarray(blocked)


def _save(path: Path, blocked: BoolArray) -> None:
    """Write atomically, so a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, blocked, allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def static_blocked(
    grid: JointGrid = DEFAULT_GRID,
    model: RobotModel = DEFAULT_MODEL,
    polyhedra_file: Path | None = None,
    cache_dir: Path | None = None,
) -> BoolArray:
    """BLOCKED units of the static environment, from the cache when it is there.

    Args:
        grid: the joint grid.
        model: the robot's radii.
        polyhedra_file: optional scene-format TOML with further static obstacles.
        cache_dir: where to keep the cache (default `default_cache_dir()`).

    Returns:
        Boolean array of `grid.shape` (a fresh copy the caller may modify).

    Raises:
        ValueError: the polyhedra file is not a valid scene.
        OSError: the polyhedra file cannot be read.
    """
    directory = default_cache_dir() if cache_dir is None else Path(cache_dir)
    path = directory / f"static-{cache_key(grid, model, polyhedra_file)}.npy"
    if path.exists():
        cached = _load(path, grid)
        if cached is not None:
            log.debug("static environment from cache %s", path)
            return cached
    blocked = blocked_units(static_obstacles(polyhedra_file), grid, model, "exact")
    try:
        _save(path, blocked)
        log.info("static environment: %d BLOCKED units cached in %s", int(blocked.sum()), path)
    except OSError as err:  # a read-only cache still gives the right answer
        log.warning("cannot cache the static environment in %s: %s", path, err)
    return blocked
