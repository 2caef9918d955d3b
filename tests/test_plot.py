"""`aid plot`: the Fig. 1 picture of an episode and the bench picture, read back as pixels."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from belief_service.core.scenario import Scenario
from launcher.recording import plot

ROOT = Path(__file__).resolve().parent.parent


def aid(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=240)


@pytest.fixture(scope="module")
def record_dir(tmp_path_factory) -> Path:
    """A short 3-agent greedy episode, written as a bench would."""
    sc = Scenario(agents=3, budget=0.6)
    d = tmp_path_factory.mktemp("episode")
    with open(d / "records.jsonl", "w") as f:
        for seed in (0, 1):
            rec = run_episode(sc, seed, [make_planner("greedy") for _ in range(3)]).record
            f.write(json.dumps(rec) + "\n")
    return d


@pytest.fixture(scope="module")
def record(record_dir) -> dict:
    return plot.load_records(record_dir)[0]


def panel_pixels(png: Path, fig, axes) -> list[np.ndarray]:
    """The pixels inside each axes' box (matplotlib measures from the bottom)."""
    img = mpimg.imread(png)[..., :3]
    h = img.shape[0]
    assert img.shape[:2] == (round(fig.get_figheight() * fig.dpi),
                             round(fig.get_figwidth() * fig.dpi))
    out = []
    for ax in axes:
        b = ax.get_window_extent()
        out.append(img[int(h - b.y1) + 1:int(h - b.y0) - 1, int(b.x0) + 1:int(b.x1) - 1])
    return out


def test_episode_plot_has_six_panels_none_blank(record, tmp_path):
    fig, axes = plot.episode_figure(record)
    png = tmp_path / "fig1.png"
    fig.savefig(png, dpi=fig.dpi)
    assert len(axes) == 6
    titles = " | ".join(ax.get_title() for ax in axes)
    for word in ("trajectories", "GP mean", "standard deviation", "ground truth",
                 "high-interest", "intent"):
        assert word in titles
    for ax, pixels in zip(axes, panel_pixels(png, fig, axes), strict=True):
        assert pixels.size > 1000, ax.get_title()
        assert pixels.var() > 1e-3, f"panel {ax.get_title()!r} is blank"


def test_replay_matches_the_record(record):
    sc = Scenario(**record["scenario"])
    end = plot.snapshot(record)
    assert end.trace == pytest.approx(record["final_trace"], rel=1e-6)
    assert end.at == pytest.approx(sc.agents * sc.budget)
    assert end.belief.n == len(record["measurements"])
    assert set(end.plans) == set(range(sc.agents))
    start = plot.snapshot(record, at=0.0)
    assert start.belief.n == 0 and start.trace == pytest.approx(sc.grid ** 2)
    # A cut lands on a decision: the record's own trace curve at that team distance.
    team, trace = record["trace_curve"][3]
    mid = plot.snapshot(record, at=team + 1e-9)
    assert mid.at == pytest.approx(team)
    assert mid.trace == pytest.approx(trace, rel=1e-6)
    assert sum(len(p) for p in mid.paths) < sum(len(p) for p in end.paths)


def test_cli_writes_png_beside_the_record_and_selects(record_dir):
    r = aid("plot", str(record_dir), "--episode", "1", "--at", "0.6", "--agent", "2")
    assert r.returncode == 0, r.stderr
    png = record_dir / "plot-greedy-3a-s1.png"
    assert r.stdout.strip() == f"wrote {png}"
    assert mpimg.imread(png)[..., :3].var() > 1e-3
    r = aid("plot", str(record_dir), "--episode", "7")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "aid: error: Invalid value for '--episode': no record with seed 7 (have: 0, 1)"]
    r = aid("plot", str(record_dir / "missing"))
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_animation_is_a_gif_of_several_frames(record, tmp_path):
    from PIL import Image

    gif = tmp_path / "episode.gif"
    plot.animate_episode(record, gif, frames=3, dpi=30, fps=2)
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames >= 3


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "tmp"
    r = aid("bench", "--planners", "greedy,random", "--agents", "2", "--seeds", "0-1",
            "--budget", "0.4", "--workers", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_bench_plot_two_planners(bench_dir):
    r = aid("plot", "--bench", str(bench_dir))
    assert r.returncode == 0, r.stderr
    png = bench_dir / "bench.png"
    assert r.stdout.strip() == f"wrote {png}"
    assert mpimg.imread(png)[..., :3].var() > 1e-3
    records = plot.load_records(bench_dir)
    fig, axes = plot.bench_figure(records)
    assert len(axes) == 3  # trace bars, time bars, one curve panel for the one team size
    labels = [t.get_text() for t in axes[2].get_legend().get_texts()]
    assert labels == ["greedy (2 ep.)", "random (2 ep.)"]


def test_bench_plot_errors(tmp_path):
    r = aid("plot", "--bench", str(tmp_path))
    assert r.returncode == 2
    assert "'--bench'" in r.stderr and "records.jsonl" in r.stderr
    r = aid("plot")
    assert r.returncode == 2 and "'RECORD'" in r.stderr
