"""`workcell bench`: the dissertation's headline figures beside ours, measured in the same run.

    workcell bench [--quick] [--repeat N] [--out bench/results/cell_up.md] [--json FILE]

Each row calls the package that owns the figure (vision's core, the cell model's
transform, the planner's global and local planners and its adapter) on the §6.6 scene —
the beer can upright at X = 0, Y = 310 mm, task (30, 5, 100) → (150, 5, 100) — and the
re-plan row runs the whole cell (router + four daemons on loopback) on the short
demonstration, camera frame → new trajectory at the controller.  `--quick` skips that.
Times are medians over `--repeat` runs; ratio = dissertation ÷ ours (how many times faster),
or, for the adaption savings and the BLOCKED counts (fig 4.5, one row pair per model),
ours ÷ dissertation.  `--json FILE` ("-": stdout) writes every row machine-readable:
`id`, `dissertation` (the number the ratio uses, null where the dissertation has none),
`ours` (null: not measured, `how` says why), `unit`, `ratio`, `how`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import importlib.util
import json
import logging
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cell.camera import CameraCalibration
from cell.grid import JointGrid
from cell.obstacles import Cylinder

log = logging.getLogger(__name__)

CAN = Cylinder(centre_mm=(0.0, 310.0), diameter_mm=60.0, height_mm=140.0, name="beer-can")
"""§6.6 / fig 4.5: the beer can, upright, 60 mm across, 140 mm tall, at X = 0, Y = 310 mm."""
TASK_DEG = ((30.0, 5.0, 100.0), (150.0, 5.0, 100.0))
"""§6.6: pick at base +30°, place at +150° (the poses of figs 6.17–6.28)."""
REPLAN_TARGET_MS = 100.0
RANDOM_PATHS = 30
"""§9: "after considering 30 random paths, the average improvement was only 2.8 %"."""


@dataclass(frozen=True, slots=True)
class Row:
    """One line of the table.

    Args:
        id: a stable machine-readable name (`--json`).
        figure: what is measured.
        section: where the dissertation gives it.
        theirs: the dissertation's figure as printed.
        theirs_value: the number the ratio uses (the upper end of a range); None: none given.
        ours: our figure in `unit`, None if it could not be measured.
        unit: "s", "ms", "%" (savings), "B" (bytes) or "units" (BLOCKED units).
        note: how ours was measured, or why it is missing.
    """

    id: str
    figure: str
    section: str
    theirs: str
    theirs_value: float | None
    ours: float | None
    unit: str
    note: str

    @property
    def ratio(self) -> float | None:
        """Dissertation ÷ ours for times; ours ÷ dissertation for savings and unit counts."""
        if self.ours is None or self.ours <= 0 or self.theirs_value is None:
            return None
        if self.unit in ("%", "units"):
            return self.ours / self.theirs_value
        return self.theirs_value / self.ours

    def as_json(self) -> dict[str, Any]:
        """The row for `--json`."""
        return {
            "id": self.id,
            "figure": self.figure,
            "where": self.section,
            "dissertation": self.theirs_value,
            "dissertation_text": self.theirs,
            "ours": self.ours,
            "unit": self.unit,
            "ratio": self.ratio,
            "how": self.note,
        }

    def cells(self) -> list[str]:
        """Markdown table cells."""
        if self.ours is None:
            ours = "—"
        elif self.unit == "%":
            ours = f"{self.ours:.1f} %"
        elif self.unit == "ms":
            ours = f"{self.ours:.1f} ms"
        elif self.unit == "B":
            ours = f"{self.ours:,.0f} B"
        elif self.unit == "units":
            ours = f"{self.ours:,.0f} units"
        else:
            ours = f"{self.ours * 1e3:.2f} ms" if self.ours < 1 else f"{self.ours:.2f} s"
        ratio = (
            "—"
            if self.ratio is None
            else f"{self.ratio:,.0f}×"
            if self.ratio >= 10
            else f"{self.ratio:.2f}×"
        )
        return [self.figure, self.section, self.theirs, ours, ratio, self.note]


def median_s(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """Median wall time of `repeat` calls (after one warm-up call) and the last result."""
    result = fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def bench_vision(repeat: int) -> list[Row]:
    """Frame → obstacle list, and frame → BLOCKED transfer body, on a sim frame of the can."""
    from services.vision.config import VisionConfig
    from services.vision.core import VisionCore, build_recogniser
    from services.vision.dataproc import DataProcessor
    from sim.camera import Camera

    cfg = VisionConfig()
    calibration = CameraCalibration()
    camera = Camera(calibration, seed=1)
    core = VisionCore(cfg, calibration, build_recogniser(cfg))
    t = 0.0
    while core.process(camera.render(()), t) is None:  # the calibration scan on an empty bench
        t += 0.04
    frames = [camera.render((CAN,)) for _ in range(repeat + 1)]
    found = core.process(frames[0], t)
    assert found is not None
    names = ", ".join(d.name for d in found.detections) or "nothing"
    recognise_s, result = median_s(lambda: core.process(frames[1], t), repeat)
    models = [d.model for d in result.detections]
    # A fresh Data Processor each time: its per-obstacle cache would otherwise hide the transform.
    transfer_s, body = median_s(lambda: DataProcessor(cfg.data).body(models), repeat)
    return [
        Row(
            "vision_frame_to_obstacles_s",
            "vision: frame → obstacle list",
            "§5.6 fig 5.15",
            "0.45–0.95 s",
            0.95,
            recognise_s,
            "s",
            f"256×160 sim frame; found {names}",
        ),
        Row(
            "vision_frame_to_transfer_s",
            "vision: frame → BLOCKED transfer",
            "§5.6 fig 5.17",
            "3.4–5.7 s",
            5.7,
            recognise_s + transfer_s,
            "s",
            f"+ Data Processor ({cfg.data.method}, {cfg.data.step_deg:g}°), {len(body)} B body",
        ),
    ]


def bench_transform(repeat: int) -> list[Row]:
    """The beer can into BLOCKED units at 5°, the dissertation's 2-D slices and our exact method."""
    from cell.cspace import blocked_units

    grid = JointGrid(5.0)
    rows = []
    for method in ("slices", "exact"):
        transform = functools.partial(blocked_units, [CAN], grid, method=method)
        took_s, units = median_s(transform, repeat)
        rows.append(
            Row(
                f"transform_{method}_5deg_s",
                f"transform, one obstacle ({method})",
                "§4.10 fig 4.41",
                "5.9 s",
                5.9,
                took_s,
                "s",
                f"5° grid, {int(units.sum())} of {units.size} units BLOCKED",
            )
        )
    return rows


FIG45: tuple[tuple[str, str, float | None, float | None], ...] = (
    ("slices", "2-D slices", 5.9, 2504.0),
    ("spheres", "one sphere", 9.8, 2455.0),
    ("two_spheres", "two spheres", 15.6, 2366.0),
    ("four_spheres", "four spheres", None, None),
    ("semi_solid", "semi-solid sphere", None, None),
    ("hollow", "hollow sphere", 25.8, 2476.0),
    ("exact", "simple polyhedron (ours: exact)", 29.2, 1995.0),
)
"""Fig 4.5 row by row: our method, the dissertation's model, its time (s) and BLOCKED
nodes (None: §4.8/§4.9 describe the model, the table gives no figure)."""


def bench_fig45(repeat: int) -> list[Row]:
    """Fig 4.5: the upright can into BLOCKED units at 5°, one row pair per model."""
    from cell.cspace import blocked_units

    grid = JointGrid(5.0)
    rows = []
    for method, model, their_s, their_units in FIG45:
        where = "§4.9 fig 4.5" if their_s is not None else "§4.8, §4.9"
        took_s, units = median_s(
            functools.partial(blocked_units, [CAN], grid, method=method), repeat
        )
        how = f"blocked_units(method={method!r}), 5° grid, of {units.size} units"
        rows.append(
            Row(
                f"fig45_{method}_units",
                f"fig 4.5 {model}: BLOCKED",
                where,
                f"{their_units:.0f} nodes" if their_units else "—",
                their_units,
                float(units.sum()),
                "units",
                how,
            )
        )
        rows.append(
            Row(
                f"fig45_{method}_s",
                f"fig 4.5 {model}: time",
                where,
                f"{their_s} s" if their_s else "—",
                their_s,
                took_s,
                "s",
                how,
            )
        )
    return rows


def _world(grid: JointGrid) -> Any:
    from cell.cspace import blocked_units
    from cell.static_env import static_blocked
    from services.planner.world import WorldModel

    return WorldModel.static_only(grid, static_blocked(grid)).with_obstacles(
        [CAN], blocked_units([CAN], grid)
    )


def bench_planners(repeat: int) -> list[Row]:
    """Global grid search (+ post-processing) and the local heuristic on the §6.6 task."""
    from services.planner.global_planner import GlobalPlanner
    from services.planner.local import LocalPlanner

    world = _world(JointGrid(5.0))
    global_s, plan = median_s(lambda: GlobalPlanner(world).plan(list(TASK_DEG)), repeat)
    local_s, local = median_s(lambda: LocalPlanner([CAN]).plan(list(TASK_DEG)), repeat)
    return [
        Row(
            "global_plan_5deg_s",
            "global plan (grid search + smoothing)",
            "§6.6",
            "1.4 s",
            1.4,
            global_s,
            "s",
            f"5° grid; {len(plan.path_deg)} via points, L1 {plan.l1_deg:.0f}°",
        ),
        Row(
            "local_plan_s",
            "local heuristic plan (spheres)",
            "§6.6",
            "3 s",
            3.0,
            local_s,
            "s",
            f"{len(local.path_deg)} via points, L1 {local.l1_deg:.0f}°",
        ),
    ]


def bench_rules() -> list[Row]:
    """The §8.6 rules on 30 random CLEAR paths: mean saving in the planner's time model."""
    from services.planner.adapter import apply_rules
    from services.planner.global_planner import GlobalPlanner
    from services.planner.timing import TimingConfig

    grid = JointGrid(5.0)
    world = _world(grid)
    rng = np.random.default_rng(42)
    lo, hi = np.asarray(grid.lower_deg), np.asarray(grid.upper_deg)
    savings: list[float] = []
    planner, timing = GlobalPlanner(world), TimingConfig()
    while len(savings) < RANDOM_PATHS:
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        try:
            plan = planner.plan([a, b])
        except Exception:  # noqa: BLE001 - infeasible random ends are simply redrawn
            continue
        adaption = apply_rules(plan.path_deg, world.blocked, grid, timing)
        savings.append(100.0 * adaption.saving_s / adaption.time_before_s)
    return [
        Row(
            "rules_saving_pct",
            "adaption by the §8.6 rules",
            "§8.7, §9",
            "2.8 %",
            2.8,
            float(np.mean(savings)),
            "%",
            f"mean of {RANDOM_PATHS} random paths, planner's time model (max {max(savings):.1f} %)",
        )
    ]


def bench_lut_adaption() -> list[Row]:
    """The fig 7.6 path through the controller before and after the §7.3 LUT changes.

    Runs the controller owner's bench function (bench/controller_bench.py: the whole
    controller app on the in-process plant in lock-step) rather than a copy of it.
    """
    path = Path(__file__).resolve().parents[2] / "bench" / "controller_bench.py"
    spec = importlib.util.spec_from_file_location("controller_bench", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    optimum_s, _, _ = asyncio.run(module.fig_7_6(False))
    adapted_s, _, _ = asyncio.run(module.fig_7_6(True))
    saving = 100.0 * (optimum_s - adapted_s) / optimum_s
    return [
        Row(
            "lut_adaption_saving_pct",
            "adaption by LUT changes (fig 7.6 path)",
            "§7.5",
            "15 % (7.2 → 6.2 s)",
            15.0,
            saving,
            "%",
            f"controller on the in-process plant, lock-step: {optimum_s:.2f} → {adapted_s:.2f} s",
        )
    ]


def _replans(scenario: Path, loaded: bool) -> dict[str, Any]:
    """One whole-cell run (router + four daemons on loopback) until two re-plans completed
    (60 s at most); its report.  `loaded`: with a busy process on every core meanwhile."""
    from services.cellup.console import Console
    from services.cellup.runner import Cell, CellOptions
    from services.cellup.supervisor import busy_cores
    from sim.scenario import load_scenario

    async def run(console: Console) -> dict[str, Any]:
        options = CellOptions(
            scenario=scenario, cell="bench", extra={"controller": ["--no-calibrate"]}
        )
        async with Cell(options, console) as cell:
            load = busy_cores() if loaded else contextlib.nullcontext()
            async with load:
                tasks = asyncio.create_task(
                    cell.run_tasks(load_scenario(scenario).task_messages), name="bench.tasks"
                )
                try:
                    await cell.wait_until(
                        lambda: sum(r.latency_ms is not None for r in cell.recorder.replans) >= 2,
                        60,
                    )
                except TimeoutError:
                    log.warning("bench: the cell did not re-plan twice within 60 s")
                tasks.cancel()
            return cell.report()

    with open(os.devnull, "w") as quiet:
        return asyncio.run(run(Console(quiet)))


def replan_rows(report: dict[str, Any], loaded: bool) -> list[Row]:
    """The re-plan latency rows of one run's report (frame of the change → new trajectory
    at the controller): the worst against the dissertation, p50 and p99 against our target."""
    tag, how = ("_loaded", "with a busy process on each core, ") if loaded else ("", "")
    done = [r for r in report["replans"] if r["latency_ms"] is not None]
    latencies = [float(r["latency_ms"]) for r in done]
    n = len(latencies)
    if not latencies:
        why = f"{how}no re-plan completed"
        return [
            Row(
                f"replan{tag}_worst_s",
                "re-plan after a new obstacle",
                "§6.6",
                "< 9 s",
                9.0,
                None,
                "s",
                why,
            ),
            Row(f"replan{tag}_p50_ms", "re-plan latency p50", "", "", None, None, "ms", why),
            Row(f"replan{tag}_p99_ms", "re-plan latency p99", "", "", None, None, "ms", why),
        ]
    worst = max(done, key=lambda r: r["latency_ms"])
    worst_ms = float(worst["latency_ms"])
    stages = (
        f"frame → ENVIRONMENT-CHANGED {1e3 * (worst['changed_t'] - worst['frame_t']):.0f} ms,"
        f" → BLOCKED transfer {1e3 * (worst['world_t'] - worst['frame_t']):.0f} ms,"
        f" → locus {worst['eof_latency_ms']:.0f} ms"
    )
    verdict = "meets" if worst_ms < REPLAN_TARGET_MS else "misses"
    few = f"{how}{n} re-plan(s) of one run ({', '.join(f'{v:.0f}' for v in latencies)} ms)"
    return [
        Row(
            f"replan{tag}_worst_s",
            f"re-plan after a new obstacle (frame → controller){' under load' if loaded else ''}",
            "§6.6",
            "< 9 s",
            9.0,
            worst_ms / 1e3,
            "s",
            f"whole cell, worst of {few}"
            f" {verdict} the {REPLAN_TARGET_MS:.0f} ms target; worst: {stages};"
            f" collisions {len(report['collisions'])}",
        ),
        Row(
            f"replan{tag}_p50_ms",
            "re-plan latency p50",
            "",
            "",
            None,
            float(np.percentile(latencies, 50)),
            "ms",
            few,
        ),
        Row(
            f"replan{tag}_p99_ms",
            "re-plan latency p99",
            "",
            "",
            None,
            float(np.percentile(latencies, 99)),
            "ms",
            f"{few}; with so few events p99 is their maximum (issue #16 asks 50)",
        ),
    ]


def bench_replan(scenario: Path) -> list[Row]:
    """The whole cell on loopback, quiet and with every core busy."""
    return replan_rows(_replans(scenario, loaded=False), False) + replan_rows(
        _replans(scenario, loaded=True), True
    )


def bench_one_degree() -> list[Row]:
    """The BLOCKED transfer at 1° (the can), and the live cell at 1° (not built)."""
    from cell.cspace import blocked_units
    from protocol.transfer import encode_blocked

    grid = JointGrid(1.0)
    units = blocked_units([CAN], grid)
    body = encode_blocked(grid.step_deg, units)
    return [
        Row(
            "transfer_1deg_bytes",
            "BLOCKED transfer body at 1°, the can",
            "§4.10",
            "—",
            None,
            float(len(body)),
            "B",
            f"{int(units.sum()):,} of {units.size:,} units BLOCKED, protocol.transfer coding",
        ),
        Row(
            "replan_1deg_p50_ms",
            "re-plan latency p50 at 1°",
            "",
            "",
            None,
            None,
            "ms",
            "not measured: the live cell runs at 5° only (issue #16)",
        ),
    ]


def table(rows: list[Row]) -> str:
    """The markdown table."""
    head = ["figure", "where", "dissertation", "ours", "ratio", "how ours was measured"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row.cells()) + " |" for row in rows]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The `workcell bench` options."""
    parser = argparse.ArgumentParser(prog="workcell bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="skip the whole-cell re-plan run")
    parser.add_argument("--repeat", type=int, default=10, help="timed runs per figure (default 10)")
    parser.add_argument("--scenario", type=Path, default=None, help="scenario of the re-plan run")
    parser.add_argument(
        "--out", type=Path, default=None, help="also write the table to this markdown file"
    )
    parser.add_argument(
        "--json", default=None, metavar="FILE", help='also write every row as JSON ("-": stdout)'
    )
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell bench`."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv[1:])
    scenario = args.scenario or Path(__file__).resolve().parent / "short_demo.toml"
    sections: list[tuple[str, Callable[[], list[Row]]]] = [
        ("vision", lambda: bench_vision(args.repeat)),
        ("transform", lambda: bench_transform(args.repeat)),
        ("fig 4.5 models", lambda: bench_fig45(args.repeat)),
        ("planners", lambda: bench_planners(args.repeat)),
        ("rules", bench_rules),
        ("LUT adaption", bench_lut_adaption),
        ("1° transfer", bench_one_degree),
    ]
    if not args.quick:
        sections.append(("re-plan", lambda: bench_replan(scenario)))
    rows: list[Row] = []
    for name, measure in sections:
        print(f"measuring {name} ...", file=sys.stderr, flush=True)
        try:
            rows += measure()
        except ImportError as err:  # a package not installed or not built yet: say so in the table
            log.warning("%s not measured: %s", name, err)
            rows.append(Row(name, name, "", "", None, None, "s", f"not measured: {err}"))
    text = table(rows)
    document = json.dumps([row.as_json() for row in rows], indent=2)
    if args.json == "-":
        print(document)
    else:
        print(text)
        if args.json:
            Path(args.json).write_text(document + "\n")
    if args.out:
        args.out.write_text(text + "\n")
    return 0
