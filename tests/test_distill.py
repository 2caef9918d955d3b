"""Distilling a denoiser into a narrower U-Net (trainer/distill.py), with tiny real models
and real expert data."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
import torch

from agent_node.episode import run_episode
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.scenario import Scenario
from trainer.distill import DistillConfig, distill
from trainer.expert_data import collect_episode, save_shard, write_config

SCENARIO = Scenario(agents=2, budget=0.6)
PLANNING = PlanningConfig(candidates=4, virtual="mean", sampler="ddim", steps=3)


@pytest.fixture(scope="module")
def teacher_and_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill")
    data = root / "data"
    data.mkdir()
    write_config(data, {"expert": "greedy", "scenario": SCENARIO.model_dump()})
    save_shard(data, [collect_episode(SCENARIO, s, "greedy") for s in (1000, 1001, 1002)])
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    save_checkpoint(root / "teacher", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg, planning=PLANNING)
    return root / "teacher", data


def log_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_student_learns_the_teacher_and_keeps_its_encoder_and_planning(teacher_and_data,
                                                                       tmp_path):
    teacher_dir, data = teacher_and_data
    cfg = DistillConfig(channels=(4, 8), steps=80, batch=32, lr=3e-3, warmup=5, eval_every=5,
                        eval_seeds=[], val_fraction=0.3)
    summary = distill(teacher_dir, data, tmp_path, cfg)
    rows = log_rows(tmp_path / "train_log.csv")
    assert [int(r["step"]) for r in rows] == list(range(5, 85, 5))
    first, last = float(rows[0]["val_distill"]), float(rows[-1]["val_distill"])
    # A learning test: the held-out student-teacher error must fall, by a lot.
    assert last < 0.5 * first, (first, last)
    assert summary["student_parameters"] < summary["teacher_parameters"]

    teacher, student = load_checkpoint(teacher_dir), load_checkpoint(tmp_path / "best")
    assert student.config.unet_channels == (4, 8)
    assert student.config.to_dict() | {"unet_channels": [8, 16]} == teacher.config.to_dict()
    assert student.planning == teacher.planning == PLANNING
    for a, b in zip(teacher.encoder.state_dict().values(),
                    student.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    meta = json.loads((tmp_path / "best" / "config.json").read_text())["training"]
    assert meta["method"] == "distill" and meta["teacher_version"] == teacher.version
    # The student plans in the engine like any diffusion checkpoint.
    rec = run_episode(Scenario(agents=2, budget=0.4), 0,
                      [DiffusionPlanner(student, "diffusion") for _ in range(2)],
                      "diffusion").record
    assert rec["final_trace"] > 0


def test_resume_continues_the_run_and_reuses_the_encoded_conditions(teacher_and_data, tmp_path):
    teacher_dir, data = teacher_and_data
    cfg = DistillConfig(channels=(4, 8), steps=6, batch=8, warmup=2, eval_every=3,
                        eval_seeds=[], val_fraction=0.3)
    distill(teacher_dir, data, tmp_path, cfg)
    cache = tmp_path / "conditions.pt"
    stamp = cache.stat().st_mtime_ns
    cfg.steps = 9
    summary = distill(teacher_dir, data, tmp_path, cfg, resume=True)
    assert summary["steps"] == 9
    assert [r["step"] for r in log_rows(tmp_path / "train_log.csv")] == ["3", "6", "9"]
    assert cache.stat().st_mtime_ns == stamp  # not encoded again


def test_a_fine_tuned_teacher_and_bad_widths_are_refused_naming_the_flag(teacher_and_data,
                                                                         tmp_path):
    teacher_dir, data = teacher_and_data
    cfg = PolicyConfig.tiny()
    save_checkpoint(tmp_path / "ft", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    ft_denoiser=ConditionalUnet1D.from_config(cfg))

    def aid(*args):
        return subprocess.run([sys.executable, "-m", "launcher.cli", "train", "distill",
                               "--data", str(data), "--out", str(tmp_path / "o"), *args],
                              capture_output=True, text=True, timeout=300)

    r = aid("--teacher", str(tmp_path / "ft"))
    assert r.returncode == 2 and "--teacher" in r.stderr and "fine-tuned" in r.stderr
    r = aid("--teacher", str(teacher_dir), "--channels", "4,x")
    assert r.returncode == 2 and "--channels" in r.stderr
    r = aid("--teacher", str(teacher_dir), "--channels", "6,8")  # 6 not divisible by 4 groups
    assert r.returncode == 2 and "--channels" in r.stderr and "n_groups" in r.stderr
    r = aid("--teacher", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "--teacher" in r.stderr
    assert not (tmp_path / "o").exists()  # nothing written for a refused run
