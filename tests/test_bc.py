"""Behaviour cloning (trainer/bc.py) with a tiny real model on real expert data: training
the denoiser alone on a frozen encoder keeps the encoder, encodes each observation once and
lowers the loss on the search's plans."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario
from trainer.bc import Batches, BCConfig, encode_all, spread, train_bc
from trainer.expert_data import ExpertData, collect_episode, save_shard, write_config

SC = Scenario(agents=2, budget=0.6)
EXPERT = "shoot@candidates=16,method=cem,iterations=2"


def elite_data(path, seeds=(5000, 5001), elite=3):
    path.mkdir(parents=True)
    save_shard(path, [collect_episode(SC, s, EXPERT, elite=elite) for s in seeds])
    write_config(path, {"expert": EXPERT, "scenario": SC.model_dump(), "seeds": list(seeds)})
    return ExpertData.load(path)


def tiny_init(path):
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)
    return path


def test_encode_all_encodes_each_observation_once_and_as_the_encoder_does(tmp_path):
    data = elite_data(tmp_path / "data")
    policy = load_checkpoint(tiny_init(tmp_path / "init"))
    batches = Batches(data, policy.config, SC.mu_th, "cpu")
    calls = []
    policy.encoder.register_forward_hook(lambda m, i, o: calls.append(len(o)))
    lookup = encode_all(policy.encoder, batches, data)
    decisions = len(data) // 4  # each decision's walked path and 3 of the search's plans
    assert sum(calls) == decisions
    idx = np.array([0, 1, decisions, len(data) - 1, 5])
    cond, x0 = lookup(idx)
    inp, want_x0 = batches(idx)
    with torch.no_grad():
        want = policy.encoder(inp)
    assert torch.allclose(cond, want, atol=1e-5)
    assert torch.equal(x0, want_x0)
    # an elite sample has its decision's condition and its own action
    first_elite = int((data.episode == 0).sum()) // 4  # episode 0's decisions come first
    assert torch.equal(lookup(np.array([first_elite]))[0], lookup(np.array([0]))[0])


def test_a_frozen_encoder_stays_and_the_denoiser_learns(tmp_path):
    elite_data(tmp_path / "data")
    init = tiny_init(tmp_path / "init")
    cfg = BCConfig(preset="tiny", steps=80, batch=32, n_noise=2, lr=3e-3, warmup=5,
                   eval_every=40, eval_seeds=[], init=init, freeze_encoder=True)
    summary = train_bc(tmp_path / "data", tmp_path / "bc", cfg)
    assert summary["steps"] == 80
    start, end = load_checkpoint(init), load_checkpoint(tmp_path / "bc" / "last")
    for a, b in zip(start.encoder.state_dict().values(), end.encoder.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)  # not a bit of the encoder moved
    assert any(not torch.equal(a, b) for a, b in zip(
        start.denoiser.state_dict().values(), end.denoiser.state_dict().values(), strict=True))
    log = (tmp_path / "bc" / "train_log.csv").read_text().splitlines()[1:]
    first, last = (float(line.split(",")[4]) for line in (log[0], log[-1]))
    assert last < first  # the held-out loss fell


def test_a_policy_of_six_node_features_sees_the_interest_margin(tmp_path):
    """Batches gives a 6-feature policy each node's mean + beta * std - mu_th as the planner
    computes it (observation.build_frame), and a 5-feature policy the 5 features as before."""
    import dataclasses

    from agent_node.core.episode import run_episode
    from agent_node.core.planner import Observation
    from agent_node.planners import make_planner
    from agent_node.policy.observation import build_frame
    from belief_service.core.field import Environment, new_belief

    data = elite_data(tmp_path / "data", seeds=(5000,), elite=1)
    five = PolicyConfig.tiny()
    six = dataclasses.replace(five, node_features=6)
    idx = np.arange(0, len(data), 3)
    plain, _ = Batches(data, five, SC.mu_th, "cpu")(idx)
    seeing, _ = Batches(data, six, SC.mu_th, "cpu")(idx)
    nodes = seeing.node_feats.numpy()
    assert plain.node_feats.shape[-1] == 5 and nodes.shape[-1] == 6
    assert np.array_equal(nodes[..., :5], plain.node_feats.numpy())
    np.testing.assert_allclose(nodes[..., 5], nodes[..., 2] + SC.beta * nodes[..., 3] - SC.mu_th,
                               atol=1e-6)
    env = Environment.make(SC, 5000)
    belief = new_belief(SC)
    belief.add(env.start[None], env.truth(env.start[None]))
    obs = Observation(position=env.start.copy(), remaining=0.6, distance=0.0, residual=0.0,
                      belief=belief, roadmap=env.roadmap, peers={})
    frame = build_frame(obs, env.roadmap, SC.mu_th, SC.beta).node_feats
    assert frame.shape[1] == 6
    np.testing.assert_allclose(frame[:, 5], frame[:, 2] + SC.beta * frame[:, 3] - SC.mu_th,
                               atol=1e-6)
    assert np.array_equal(frame[:, :5], build_frame(obs, env.roadmap, SC.mu_th).node_feats)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "six", encoder=ObservationEncoder(six),
                    denoiser=ConditionalUnet1D.from_config(six), config=six)
    record = run_episode(SC, 3, [make_planner(f"diffusion:{tmp_path / 'six'}")
                                 for _ in range(SC.agents)], "p").record
    assert np.isfinite(record["final_trace"])


def test_an_init_of_five_node_features_is_widened_to_the_same_function(tmp_path):
    import dataclasses

    import pytest

    from trainer.bc import init_encoder_state

    start = load_checkpoint(tiny_init(tmp_path / "init"))
    cfg = BCConfig(preset="tiny", init=tmp_path / "init", interest=True)
    wide = ObservationEncoder(dataclasses.replace(start.config, node_features=6))
    wide.load_state_dict(init_encoder_state(start, cfg))
    g = torch.Generator().manual_seed(1)
    n = 12
    nodes = torch.randn(2, start.config.frames, n, 6, generator=g)
    pos = torch.randn(n, start.config.pos_enc_dim, generator=g)
    agent = torch.randn(2, start.config.frames, 4, generator=g)
    nb = torch.randint(0, n, (n, 3), generator=g)
    with torch.no_grad():
        got = wide({"node_feats": nodes, "pos_enc": pos, "agent_feats": agent, "neighbors": nb})
        want = start.encoder({"node_feats": nodes[..., :5], "pos_enc": pos,
                              "agent_feats": agent, "neighbors": nb})
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="drop --freeze-encoder"):
        init_encoder_state(start, dataclasses.replace(cfg, freeze_encoder=True))
    with pytest.raises(ValueError, match="is not of preset 'cpu'"):
        init_encoder_state(start, dataclasses.replace(cfg, preset="cpu"))


def test_several_data_directories_read_as_one_set(tmp_path):
    """Data of two team sizes, collected apart, is one training set: every sample of each,
    its episode and previous-frame links kept; a different interest test is refused."""
    two = elite_data(tmp_path / "two", seeds=(5000,), elite=1)
    sc3 = Scenario(agents=3, budget=0.6)
    (tmp_path / "three").mkdir()
    save_shard(tmp_path / "three", [collect_episode(sc3, 5001, EXPERT, elite=1)])
    write_config(tmp_path / "three", {"expert": EXPERT, "scenario": sc3.model_dump(),
                                      "seeds": [5001]})
    three = ExpertData.load(tmp_path / "three")
    both = ExpertData.load([tmp_path / "two", tmp_path / "three"])
    assert len(both) == len(two) + len(three) and len(both.seeds) == 2
    assert np.array_equal(both.actions, np.concatenate([two.actions, three.actions]))
    assert np.array_equal(both.prev[len(two):], three.prev + len(two))
    assert np.array_equal(both.episode[len(two):], three.episode + 1)
    nodes, _ = both.frames(np.arange(len(two), len(both)), SC.mu_th)
    assert np.array_equal(nodes, three.frames(np.arange(len(three)), SC.mu_th)[0])
    assert both.config["seeds"] == [5000, 5001] and len(both.config["sources"]) == 2

    other = Scenario(agents=3, budget=0.6, mu_th=0.5)
    (tmp_path / "other").mkdir()
    write_config(tmp_path / "other", {"expert": EXPERT, "scenario": other.model_dump(),
                                      "seeds": [5001]})
    save_shard(tmp_path / "other", [collect_episode(other, 5001, EXPERT, elite=1)])
    with pytest.raises(ValueError, match="mu_th"):
        ExpertData.load([tmp_path / "two", tmp_path / "other"])


def test_the_validation_samples_cover_every_held_out_episode():
    # 5 held-out episodes of 1,000 samples each: the 1,024 validation samples reach all 5
    # (the first 1,024 would be one episode and a bit of the next).
    idx = np.arange(10_000, 15_000)
    val = spread(idx)
    assert len(val) == 1024 and np.all(np.diff(val) > 0)
    assert val[0] == idx[0] and val[-1] == idx[-1]
    assert set((val - idx[0]) // 1000) == set(range(5))
    few = np.array([3, 7, 9])
    assert np.array_equal(spread(few), few)
