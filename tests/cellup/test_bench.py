"""`workcell bench`: every row machine-readable with --json, the re-plan rows from a report."""

from __future__ import annotations

import json

import pytest

from services.cellup import bench

KEYS = {
    "id",
    "figure",
    "where",
    "dissertation",
    "dissertation_text",
    "ours",
    "unit",
    "ratio",
    "how",
}


def replan(latency_ms: float | None) -> dict[str, object]:
    return {
        "latency_ms": latency_ms,
        "frame_t": 10.0,
        "changed_t": 10.02,
        "world_t": 10.03,
        "eof_latency_ms": 40.0,
    }


def test_the_replan_rows_give_worst_p50_and_p99_of_the_run() -> None:
    report = {"replans": [replan(50.0), replan(None), replan(70.0), replan(90.0)], "collisions": []}
    rows = {r.id: r for r in bench.replan_rows(report, loaded=True)}
    assert set(rows) == {"replan_loaded_worst_s", "replan_loaded_p50_ms", "replan_loaded_p99_ms"}
    assert rows["replan_loaded_worst_s"].ours == pytest.approx(0.09)
    assert rows["replan_loaded_worst_s"].ratio == pytest.approx(100.0)  # 9 s / 90 ms
    assert rows["replan_loaded_p50_ms"].ours == pytest.approx(70.0)
    assert rows["replan_loaded_p99_ms"].ours == pytest.approx(89.6)
    assert "3 re-plan(s)" in rows["replan_loaded_p50_ms"].note
    # no re-plan: rows without a figure, saying why
    empty = bench.replan_rows({"replans": [replan(None)], "collisions": []}, loaded=False)
    assert [r.id for r in empty] == ["replan_worst_s", "replan_p50_ms", "replan_p99_ms"]
    assert all(r.ours is None and r.ratio is None and "no re-plan" in r.note for r in empty)


def test_bench_json_has_every_row_machine_readable(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench.main(["bench", "--quick", "--repeat", "1", "--json", "-"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert all(set(row) == KEYS for row in rows)
    ids = [row["id"] for row in rows]
    assert len(ids) == len(set(ids))
    by_id = {row["id"]: row for row in rows}
    assert by_id["transfer_1deg_bytes"]["ours"] > 0 and by_id["transfer_1deg_bytes"]["unit"] == "B"
    assert by_id["replan_1deg_p50_ms"]["ours"] is None  # not built: said, not faked
    plan = by_id["global_plan_5deg_s"]
    assert plan["ratio"] == pytest.approx(plan["dissertation"] / plan["ours"])


def test_fig45_has_a_row_pair_per_model_with_the_dissertation_s_figures() -> None:
    rows = {r.id: r for r in bench.bench_fig45(1)}
    for method, _, their_s, their_units in bench.FIG45:
        units, took = rows[f"fig45_{method}_units"], rows[f"fig45_{method}_s"]
        assert (units.theirs_value, took.theirs_value) == (their_units, their_s)
    assert rows["fig45_slices_units"].ours == 2002  # forwards and backwards, not both twice
    assert rows["fig45_exact_units"].ours < rows["fig45_four_spheres_units"].ours  # type: ignore[operator]
    spheres = rows["fig45_spheres_units"]
    assert spheres.ratio == pytest.approx(spheres.ours / 2455)  # type: ignore[operator]
    assert rows["fig45_hollow_units"].ours == rows["fig45_spheres_units"].ours  # filled inside
