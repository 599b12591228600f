"""``paired.md`` and its figure: differences to the reference, paired by layout seed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from formula_mpc.experiments.paired import (
    PAIRED_METRICS,
    method_summaries,
    paired_by_seed,
    paired_differences,
    render_paired,
)
from formula_mpc.experiments.presets import APF, CLF_CBF_QP, FORMULA, MethodSpec, Preset
from formula_mpc.experiments.results import wilson_interval

TWIN = MethodSpec("formula-twin", "formula")
"""A second label for FORMULA itself: its runs equal the reference's."""


def preset(*methods: MethodSpec, scenarios: tuple[str, ...] = ("paper-2",)) -> Preset:
    return Preset(
        name="p", seeds=5, scenarios=scenarios, methods=(FORMULA, *methods), ablation=None
    )


def row(method: str, seed: int, scenario: str = "paper-2", **metrics: object) -> dict:
    return {"scenario": scenario, "group": "team", "followers": 2, "method": method,
            "seed": seed, "status": "ok", **metrics}  # fmt: skip


FORMULA_ERROR = [0.10, 0.12, 0.09, 0.15, 0.11]
APF_ERROR = [0.30, 0.25, 0.31, 0.40, 0.20]


def synthetic_rows() -> list[dict]:
    rows = []
    for k in range(5):
        common = {"safety_rate": 1.0 - 0.01 * k, "collisions": 0, "mission_time_s": 20.0 + k}
        rows.append(row("formula", k, avg_formation_error=FORMULA_ERROR[k], success=True, **common))
        rows.append(row("formula-twin", k, avg_formation_error=FORMULA_ERROR[k], success=True,
                        **common))  # fmt: skip
        rows.append(
            row("apf", k, avg_formation_error=APF_ERROR[k], success=k < 2, safety_rate=0.5,
                collisions=k, mission_time_s=None if k == 4 else 30.0)
        )  # fmt: skip
    return rows


def only(differences: list, method: str, key: str):  # type: ignore[no-untyped-def]
    (found,) = [d for d in differences if d.method == method and d.metric.key == key]
    return found


def test_paired_difference_is_the_mean_of_per_layout_differences_with_a_paired_t_interval():
    found = only(paired_differences(synthetic_rows(), preset(APF)), "apf", "avg_formation_error")
    d = np.array(APF_ERROR) - np.array(FORMULA_ERROR)
    half = stats.t.ppf(0.975, 4) * d.std(ddof=1) / math.sqrt(5)
    assert found.n == 5 and found.seeds == (0, 1, 2, 3, 4)
    assert found.difference.mean == pytest.approx(d.mean(), abs=1e-12)
    assert found.difference.half_width == pytest.approx(half, rel=1e-12)
    assert found.excludes_zero == "yes"  # APF's error is larger on every layout
    text = render_paired(synthetic_rows(), preset(APF))
    assert text is not None
    assert f"{d.mean():.4f} ± {half:.4f} | yes |" in text
    assert "paired Student t" in text and "method - formula" in text


def test_mission_time_pairs_only_the_layouts_where_both_arrived() -> None:
    found = only(paired_differences(synthetic_rows(), preset(APF)), "apf", "mission_time_s")
    assert found.seeds == (0, 1, 2, 3)
    assert found.differences == pytest.approx([30.0 - (20.0 + k) for k in range(4)])


def test_a_method_identical_to_the_reference_differs_by_zero_and_does_not_exclude_it() -> None:
    differences = paired_differences(synthetic_rows(), preset(TWIN))
    assert {d.metric.key for d in differences} >= {"avg_formation_error", "safety_rate"}
    for d in differences:
        assert d.difference.mean == 0.0 and d.difference.half_width == 0.0
        assert d.excludes_zero == "no"


def test_mismatched_seeds_are_paired_only_on_common_seeds() -> None:
    rows = [row("formula", k, safety_rate=0.9 + 0.01 * k) for k in (0, 1, 2, 3)]
    rows += [row("apf", k, safety_rate=0.5) for k in (2, 3, 4, 5)]
    rows.append(row("apf", 1, safety_rate=0.1) | {"status": "error"})  # failed: not paired
    rows.append(row("apf", 0, safety_rate=float("nan")))  # not finite: not paired
    pairs = paired_by_seed(rows, "paper-2", "formula", "apf", "safety_rate")
    assert pairs == {2: (0.92, 0.5), 3: (0.93, 0.5)}
    found = only(paired_differences(rows, preset(APF)), "apf", "safety_rate")
    assert found.seeds == (2, 3)
    assert found.difference.mean == pytest.approx(0.5 - 0.925)


def test_a_single_pair_has_no_interval() -> None:
    rows = [row("formula", 0, safety_rate=0.9), row("apf", 0, safety_rate=0.5)]
    found = only(paired_differences(rows, preset(APF)), "apf", "safety_rate")
    assert found.n == 1 and found.difference.half_width is None and found.excludes_zero == "n/a"


def test_wilson_interval_matches_a_hand_computation() -> None:
    # 8 of 10 at 95%: z = 1.959964; centre (0.8 + z^2/20) / (1 + z^2/10), half
    # z sqrt(0.8 * 0.2 / 10 + z^2/400) / (1 + z^2/10): [0.4902, 0.9433] (Newcombe 1998)
    z = 1.959963984540054
    scale = 1 + z * z / 10
    centre = (0.8 + z * z / 20) / scale
    half = z * math.sqrt(0.016 + z * z / 400) / scale
    low, high = wilson_interval(8, 10)
    assert (low, high) == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert (round(low, 4), round(high, 4)) == (0.4902, 0.9433)
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == pytest.approx(1.0)
    assert 0.0 < wilson_interval(0, 5)[1] < 1.0  # not empty at p = 0
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_method_summary_gives_success_rate_with_wilson_interval_and_total_collisions() -> None:
    summaries = {s.method: s for s in method_summaries(synthetic_rows(), preset(APF))}
    apf = summaries["apf"]
    assert (apf.successes, apf.success_runs, apf.collisions) == (2, 5, 0 + 1 + 2 + 3 + 4)
    assert apf.success_interval == pytest.approx(wilson_interval(2, 5))
    assert summaries["formula"].success_rate == 1.0
    text = render_paired(synthetic_rows(), preset(APF))
    low, high = wilson_interval(2, 5)
    assert f"0.400 [{low:.3f}, {high:.3f}] (2 of 5)" in text
    assert "Wilson score interval" in text


def test_a_metric_no_row_reports_is_left_out() -> None:
    rows = [row(m, k, safety_rate=0.5 + 0.1 * k) for m in ("formula", "apf") for k in range(3)]
    text = render_paired(rows, preset(APF, CLF_CBF_QP))  # clf-cbf-qp never ran
    assert text is not None
    assert "Safety rate" in text
    for metric in PAIRED_METRICS[1:]:
        assert f"| {metric.label} |" not in text
    assert "clf-cbf-qp" not in text


def test_no_paired_table_without_the_reference() -> None:
    rows = [row("apf", k, safety_rate=0.5) for k in range(3)]
    assert render_paired(rows, preset(APF)) is None  # the reference has no run
    no_formula = Preset(name="p", seeds=2, methods=(APF, CLF_CBF_QP), ablation=None)
    assert render_paired(rows, no_formula) is None  # the reference is not a team method


def test_paired_figure_is_written_for_synthetic_rows(tmp_path: Path) -> None:
    from formula_mpc.experiments.figures import plot_paired_differences

    rows = synthetic_rows()
    rows += [r | {"scenario": "paper-4"} for r in rows]
    path = plot_paired_differences(
        rows, preset(APF, TWIN, scenarios=("paper-2", "paper-4")), tmp_path / "paired.png"
    )
    assert path is not None and path.stat().st_size > 10_000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_paired_differences(rows[:1], preset(APF), tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()


def test_an_old_sweep_preset_without_reference_loads() -> None:
    old = Preset.quick().to_dict()
    del old["reference"]
    loaded = Preset.from_dict(json.loads(json.dumps(old)))
    assert loaded.reference == "formula" and loaded == Preset.quick()
    custom = Preset(name="c", seeds=1, reference="apf")
    assert Preset.from_dict(json.loads(json.dumps(custom.to_dict()))).reference == "apf"


def test_write_reports_writes_paired_md_and_its_figure(tmp_path: Path) -> None:
    from formula_mpc.experiments import plan, write_reports

    chosen = Preset(
        name="p",
        seeds=5,
        scenarios=("paper-2",),
        methods=(FORMULA, APF),
        deadlock_scenarios=(),
        deadlock_methods=(),
        ablation=None,
    )
    rows = tuple(r for r in synthetic_rows() if r["method"] != "formula-twin")
    paths = write_reports(tmp_path, rows, chosen, plan(chosen))
    assert paths["paired.md"].read_text() == render_paired(rows, chosen)
    assert paths["figures/paired_differences.png"].stat().st_size > 0
    assert not list(tmp_path.glob("**/.*.tmp"))
