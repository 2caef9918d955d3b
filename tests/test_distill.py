"""Distilling a denoiser into a narrower U-Net (trainer/distill.py), with tiny real models
and real expert data."""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys

import pytest
import torch

from agent_node.core.episode import run_episode
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario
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
    peers = tmp_path / "peers"  # a teacher seeing another belief than the data stores
    teacher = load_checkpoint(teacher_dir)
    save_checkpoint(peers, encoder=teacher.encoder, denoiser=teacher.denoiser,
                    config=teacher.config,
                    planning=dataclasses.replace(teacher.planning, belief_seen="peers"))
    r = aid("--teacher", str(peers))
    assert r.returncode == 2 and "--teacher" in r.stderr and "belief_seen=own" in r.stderr
    assert not (tmp_path / "o").exists()  # nothing written for a refused run


WARM_PLANNING = PlanningConfig(candidates=4, virtual="mean", sampler="ddim", steps=3,
                               warm_candidates=2, warm_level=2)


def test_a_one_step_student_learns_the_teachers_chain_and_plans_in_one_call(teacher_and_data,
                                                                           tmp_path):
    teacher_dir, data = teacher_and_data
    teacher = load_checkpoint(teacher_dir)
    warm_teacher = tmp_path / "teacher"  # the same weights, planning with warm candidates
    save_checkpoint(warm_teacher, encoder=teacher.encoder, denoiser=teacher.denoiser,
                    config=teacher.config, planning=WARM_PLANNING)
    cfg = DistillConfig(channels=(4, 8), steps=80, batch=32, lr=1e-2, warmup=5, eval_every=5,
                        eval_seeds=[], val_fraction=0.3, target="chain")
    summary = distill(warm_teacher, data, tmp_path / "o", cfg)
    rows = log_rows(tmp_path / "o" / "train_log.csv")
    first, last = float(rows[0]["val_distill"]), float(rows[-1]["val_distill"])
    # The held-out chain error falls (0.88 -> 0.61 here). Less than the noise target's
    # halving: an untrained teacher's chain clamps most of its first x0 guesses to +-1, a
    # step function of the noise that a 4-8 channel student can only smooth.
    assert last < 0.8 * first, (first, last)
    assert rows[-1]["val_noise"] == ""  # a one-step student predicts no noise
    assert summary["config"]["target"] == "chain"

    student = load_checkpoint(tmp_path / "o" / "best")
    assert student.config.prediction == "x0" and teacher.config.prediction == "eps"
    assert student.planning == PlanningConfig(candidates=4, virtual="mean", sampler="direct",
                                              warm_candidates=2, warm_level=2)
    planners = [DiffusionPlanner(student, "aid") for _ in range(2)]
    rec = run_episode(Scenario(agents=2, budget=0.4), 0, planners, "aid").record
    assert {d["evaluations"]["denoiser"] for d in rec["decisions"]} == {1}
    assert rec["final_trace"] > 0


def test_chain_targets_are_what_the_teachers_sampler_makes_of_the_same_noise(teacher_and_data):
    from trainer.distill import ChainTargets

    teacher = load_checkpoint(teacher_and_data[0])
    ddpm, torch_model = teacher.ddpm, teacher.denoiser.eval()
    cond = torch.randn(3, teacher.config.cond_dim)
    x0 = torch.rand(3, 8, 2) * 2 - 1
    x, k, c, target = ChainTargets(ddpm, torch_model, WARM_PLANNING)(x0, cond, 2)
    assert k.tolist() == [5, 5, 5, 2, 2, 2]  # half the draws warm, at the warm level
    # cold: the planner's own DDIM chain from the same noise
    g = torch.Generator().manual_seed(5)
    noise = torch.randn(1, 8, 2, generator=g)
    g.manual_seed(5)
    out = ddpm.sample(torch_model, cond[:1], 1, generator=g, sampler="ddim", steps=3)
    assert torch.allclose(ddpm.ddim_from(torch_model, noise, 5, cond[:1], 3), out.x0[0],
                          atol=1e-6)
    # warm: the chain entered at its step 2 runs steps 2 and 0 only
    manual, _ = ddpm.ddim_mean_std(torch_model, x[3:], 2, 0, c[3:], 0.0)
    manual, _ = ddpm.ddim_mean_std(torch_model, manual, 0, -1, c[3:], 0.0)
    assert torch.allclose(target[3:], manual.clamp(-1, 1), atol=1e-6)


def test_chain_needs_a_deterministic_ddim_teacher_and_init_the_students_widths(
        teacher_and_data, tmp_path):
    teacher_dir, data = teacher_and_data
    teacher = load_checkpoint(teacher_dir)
    ddpm_teacher = tmp_path / "ddpm"
    save_checkpoint(ddpm_teacher, encoder=teacher.encoder, denoiser=teacher.denoiser,
                    config=teacher.config, planning=PlanningConfig(candidates=4))

    def aid(*args):
        return subprocess.run([sys.executable, "-m", "launcher.cli", "train", "distill",
                               "--data", str(data), "--out", str(tmp_path / "o"), *args],
                              capture_output=True, text=True, timeout=300)

    r = aid("--teacher", str(ddpm_teacher), "--target", "chain")
    assert r.returncode == 2 and "--target" in r.stderr and "DDIM" in r.stderr
    r = aid("--teacher", str(teacher_dir), "--target", "noisy")
    assert r.returncode == 2 and "--target" in r.stderr
    r = aid("--teacher", str(teacher_dir), "--channels", "4,8", "--init", str(teacher_dir))
    assert r.returncode == 2 and "--init" in r.stderr and "(8, 16)" in r.stderr
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="DDIM"):
        distill(ddpm_teacher, data, tmp_path / "o2", DistillConfig(steps=1, target="chain",
                                                                    eval_seeds=[]))
