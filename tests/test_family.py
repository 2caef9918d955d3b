"""Scenario families and validation suites: a seed draws the same scenario every time, a
suite's members each change one setting, and a bench groups its table by member."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from belief_service.core.family import FAMILIES, Member, family, suite
from belief_service.core.field import Environment
from belief_service.core.scenario import Scenario

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = Scenario().model_dump()


def cli(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_a_family_draws_the_same_scenario_for_the_same_seed():
    wide = family("wide")
    assert wide.draw(123) == wide.draw(123)
    assert wide.draw(123) != wide.draw(124)
    a = Member("wide", family=wide).scenario(DEFAULT, 123, None)
    b = Member("wide", family=wide).scenario(DEFAULT, 123, None)
    assert a == b
    env_a = Environment.make(Scenario(**a), 123)  # and so the same world
    assert (env_a.measure(env_a.grid) == Environment.make(Scenario(**b), 123).measure(
        env_a.grid)).all()


def test_family_draws_cover_its_ranges():
    wide = FAMILIES["wide"]
    draws = [wide.draw(s) for s in range(300)]
    for key in ("budget", "length_scale", "mu_th", "agents"):
        lo, hi = getattr(wide, key)
        values = [d[key] for d in draws]
        assert lo <= min(values) and max(values) <= hi
        assert max(values) - min(values) > 0.7 * (hi - lo), key
    sources = {d["field"]["source"] for d in draws}
    assert sources == {"bumps", "terrain", "plume"}
    peaks = {d["field"]["peaks"][0] for d in draws if d["field"]["source"] == "bumps"}
    assert min(peaks) == wide.peaks[0] and max(peaks) == wide.peaks[1]
    for d in draws[:20]:
        Scenario(**d)  # each one a valid scenario
    assert {d["field"]["source"] for d in map(FAMILIES["bumps"].draw, range(50))} == {"bumps"}


def test_a_bench_team_size_overrides_the_familys():
    m = Member("wide", family=family("wide"))
    assert m.scenario(DEFAULT, 5, 4)["agents"] == 4
    assert m.scenario(DEFAULT, 5, None)["agents"] == family("wide").draw(5)["agents"]


def test_shift_suite_members_each_change_one_setting_from_the_default():
    members = suite("shift")
    names = [m.name for m in members]
    assert names[0] == "base" and {"budget=2", "budget=5", "length_scale=0.15",
                                   "length_scale=0.4", "agents=20", "terrain",
                                   "hills"} <= set(names)
    for m in members:
        sc = m.scenario(DEFAULT, 100, 3)
        changed = {k for k in set(sc) | set(DEFAULT) if sc.get(k) != DEFAULT.get(k)}
        assert len(changed - {"extent", "units"}) == (0 if m.name == "base" else 1), m.name
    hills = next(m for m in members if m.name == "hills").scenario(DEFAULT, 100, 3)
    assert hills["field"]["source"] == "raster" and len(hills["field"]["sha256"]) == 64
    corners = [m.name for m in suite("wide-corners")]
    assert "budget=1.5" in corners and "agents=20" in corners and "plume" in corners
    with pytest.raises(ValueError, match="unknown suite"):
        suite("nope")
    assert [m.name for m in suite("shift:hills,budget=2")] == ["budget=2", "hills"]
    with pytest.raises(ValueError, match="no member 'budget=9'"):
        suite("shift:budget=9")


def test_bench_suite_groups_by_member_and_records_say_which(tmp_path):
    args = ["bench", "--suite", "shift", "--planners", "greedy,random", "--seeds", "100",
            "--baseline", "greedy", "--budget", "0.5", "--workers", "2", "--out", str(tmp_path)]
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(ln) for ln in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert len(recs) == 16
    by = {(x["member"], x["planner"]): x for x in recs}
    assert by[("agents=20", "greedy")]["agents"] == 20
    assert by[("budget=5", "greedy")]["scenario"]["budget"] == 5.0
    assert by[("base", "greedy")]["scenario"]["budget"] == 0.5  # the flag sets the base
    assert by[("hills", "random")]["scenario"]["field"]["source"] == "raster"
    meta = json.loads((tmp_path / "bench.json").read_text())
    rows = meta["summary"]["rows"]
    assert [row["member"] for row in rows][::2] == [m.name for m in suite("shift")]
    assert all(row["vs_baseline"]["seeds"] == 1 for row in rows if row["planner"] == "random")
    assert meta["members"]["budget=2"]["changes"] == {"budget": 2.0}
    with open(tmp_path / "episodes.csv") as f:
        assert {row["member"] for row in csv.DictReader(f)} == {m.name for m in suite("shift")}
    again = cli(*args, "--resume")  # a resumed suite keeps every member's episodes
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "bench.json").read_text())["resumed_records"] == 16


def test_bench_family_draws_per_seed_and_names_it(tmp_path):
    r = cli("bench", "--family", "bumps", "--planners", "greedy", "--seeds", "0-1",
            "--agents", "2", "--workers", "2", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    recs = [json.loads(ln) for ln in (tmp_path / "records.jsonl").read_text().splitlines()]
    for rec in recs:
        assert rec["family"] == "bumps" and rec["agents"] == 2
        drawn = family("bumps").draw(rec["seed"])
        assert rec["scenario"]["budget"] == drawn["budget"]
        assert rec["scenario"]["field"] == drawn["field"]
    bad = cli("bench", "--family", "nope", "--seeds", "0")
    assert bad.returncode == 2 and "--family" in bad.stderr and "unknown family" in bad.stderr


def test_collect_draws_each_seeds_scenario_from_a_family_and_keeps_it(tmp_path):
    import numpy as np

    from trainer.expert_data import ExpertData

    r = cli("collect", "--family", "bumps", "--expert", "greedy", "--seeds", "1000-1001",
            "--workers", "1", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    shard = next(tmp_path.glob("shard_*.npz"))
    with np.load(shard, allow_pickle=False) as z:
        kept = [json.loads(str(s)) for s in z["scenario"]]
        seeds = [int(s) for s in z["seed"]]
    for seed, sc in zip(seeds, kept, strict=True):
        assert sc == Member("bumps", family=family("bumps")).scenario(DEFAULT, seed, None)
    data = ExpertData.load(tmp_path)
    assert set(data.agent.tolist()) <= set(range(max(sc["agents"] for sc in kept)))
    _, agent = data.frames(np.arange(len(data)), mu_th=0.4)  # each episode's own mu_th
    want = np.array([kept[e]["mu_th"] for e in data.episode], dtype=np.float32)
    assert np.array_equal(agent[:, 1, 3], want)
    assert json.loads((tmp_path / "config.json").read_text())["family"] == "bumps"


def test_a_family_of_your_own_from_a_file(tmp_path):
    from belief_service.core.family import Family
    from belief_service.core.scenario_file import load

    examples = ROOT / "examples"
    kw, _ = load(examples / "hills.toml")
    fam = family(str(examples / "hills-family.toml"), kw["extent"])
    assert fam.name == "hills" and fam.budget == (1.5, 4.5)  # metres / 2000 m
    sc = Member("hills", family=fam).scenario({**kw, "agents": 3}, 100, None)
    assert sc["field"] == kw["field"]  # the scenario's raster is kept
    assert 1.5 <= sc["budget"] <= 4.5 and 2 <= sc["agents"] <= 8
    bad = tmp_path / "f.toml"
    bad.write_text("budget = [1.0, 2.0]\nbudgte = 3\n")
    with pytest.raises(ValueError, match=f"{bad}: unknown key 'budgte'"):
        Family.from_file(bad)
    bad.write_text("budget = [3.0, 2.0]\n")
    with pytest.raises(ValueError, match="budget must be"):
        Family.from_file(bad)
    r = cli("bench", "--scenario", str(examples / "hills.toml"), "--family",
            str(examples / "hills-family.toml"), "--planners", "greedy", "--seeds", "100",
            "--agents", "2", "--workers", "1", "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    rec = json.loads((tmp_path / "b" / "records.jsonl").read_text().splitlines()[0])
    assert rec["family"] == "hills" and rec["scenario"]["field"]["source"] == "raster"
