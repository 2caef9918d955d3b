"""The cost-growth figure: the power-law fit and its interval, the per-episode CSV, the
costbench run that writes it and `aid plot --bench FILE.csv` that draws it."""

from __future__ import annotations

import math

import matplotlib.image as mpimg
import numpy as np
import pytest

from launcher.benches.growth import COLUMNS, all_curves, power_fit, read_csv, write_csv
from launcher.recording.plot_bench import growth_figure, plot_bench
from launcher.recording.plot_records import PlotError


def test_power_fit_recovers_the_exponent_and_its_interval_holds_it():
    xs = np.array([3, 5, 10, 20, 50] * 3, float)
    exact = power_fit(xs, 2.0 * xs ** 0.4)
    assert exact["b"] == pytest.approx(0.4) and exact["a"] == pytest.approx(2.0)
    assert exact["hi"] - exact["lo"] < 1e-9  # no scatter: no width
    rng = np.random.default_rng(0)
    held = 0
    for _ in range(200):
        fit = power_fit(xs, 2.0 * xs ** 0.4 * np.exp(rng.normal(0, 0.2, len(xs))))
        held += fit["lo"] <= 0.4 <= fit["hi"]
    assert 180 <= held <= 200  # a 95% interval: about 190 of 200
    two = power_fit([3, 10], [1.0, 2.0])
    assert two["b"] == pytest.approx(math.log(2) / math.log(10 / 3)) and math.isnan(two["lo"])
    assert math.isnan(power_fit([5, 5, 5], [1, 2, 3])["b"])


def rows_of(planner: str, b: float) -> list[dict]:
    rows = []
    for axis, values in (("agents", (3, 10, 30)), ("budget", (3.0, 6.0, 12.0))):
        for seed in (100, 101):
            for x in values:
                agents, budget = (x, 3.0) if axis == "agents" else (3, x)
                t = 1.5 * x ** b * (1.1 if seed == 101 else 1.0)
                rows.append({"planner": planner, "scoring": "fast", "axis": axis,
                             "agents": agents, "budget": budget, "seed": seed,
                             "decisions": 10 * agents, "measurements": 20.0 * budget,
                             "peer_points": 2.0 * agents, "decision_cpu_ms": t,
                             "decision_ms": 2 * t, "episode_s": 0.5, "final_trace": 12.25,
                             "parts_ms": {"score": t / 2} if planner == "aid" else {}})
    return rows


def test_csv_round_trip_and_curves(tmp_path):
    rows = rows_of("greedy", 0.1) + rows_of("aid", 0.5)
    path = tmp_path / "growth.csv"
    write_csv(path, rows)
    back = read_csv(path)
    assert len(back) == len(rows)
    for a, b in zip(rows, back, strict=True):
        for k in COLUMNS:
            assert b[k] == pytest.approx(a[k], rel=1e-5) if isinstance(a[k], float) \
                else b[k] == a[k]
        assert b["parts_ms"].keys() == a["parts_ms"].keys()
    fits = {(c["planner"], c["axis"]): c for c in all_curves(back)}
    assert fits[("aid", "agents")]["fit"]["b"] == pytest.approx(0.5, abs=1e-4)
    assert fits[("greedy", "budget")]["x"] == [3.0, 6.0, 12.0]
    assert fits[("aid", "budget")]["measurements"] == [60.0, 120.0, 240.0]
    assert fits[("aid", "agents")]["seeds"] == [2, 2, 2]


def test_growth_plot_draws_both_axes_with_intervals(tmp_path):
    path = tmp_path / "growth.csv"
    write_csv(path, rows_of("greedy", 0.1) + rows_of("aid", 0.5))
    png = plot_bench(path)
    assert png == tmp_path / "growth.png" and mpimg.imread(png)[..., :3].var() > 1e-3
    fig, axes = growth_figure(read_csv(path))
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert labels[0].startswith("greedy: x^0.10 [") and labels[1].startswith("aid: x^0.50 [")
    assert "(n 240)" in [t.get_text() for t in axes[1].get_xticklabels()][-1]


@pytest.mark.parametrize("text, says", [
    ("planner,seed\ngreedy,1\n", "no column"),
    (",".join(COLUMNS) + "\ngreedy,fast,agents,3,3,100,ten,1,0,2,2,1,1\n", ":2: column decisions"),
    (",".join(COLUMNS) + "\ngreedy,fast,team,3,3,100,10,1,0,2,2,1,1\n", "axis 'team'"),
    (",".join(COLUMNS) + "\n", "no rows"),
])
def test_bad_growth_csv_names_the_problem(tmp_path, text, says):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(PlotError, match=says) as e:
        plot_bench(path)
    assert e.value.param == "--bench" and str(path) in str(e.value)
    with pytest.raises(PlotError, match="does-not-exist"):
        plot_bench(tmp_path / "does-not-exist.csv")


def test_costbench_writes_the_growth_csv(tmp_path, capsys):
    from launcher.benches.costbench import main

    path = tmp_path / "g" / "growth.csv"
    main(["--planners", "greedy", "--agents", "1,2", "--budgets", "0.5", "--seeds", "100",
          "--csv", str(path)])
    rows = read_csv(path)
    assert [(r["axis"], r["agents"], r["budget"]) for r in rows] == [
        ("agents", 1, 3.0), ("agents", 2, 3.0), ("budget", 3, 0.5)]
    assert all(r["measurements"] > 0 and r["decision_cpu_ms"] > 0 for r in rows)
    assert "score" in rows[0]["parts_ms"]
    assert f"wrote {path}" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--planners", "greedy"])  # neither --out nor --csv
    assert "--csv" in capsys.readouterr().err
