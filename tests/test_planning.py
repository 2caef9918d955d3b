"""A checkpoint's planning settings: config.json round trip, refusal with the reason, spec
overrides that change the decisions and nothing else, swaps that bring them, any planner as
an expert."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner, parse_spec, split_options, split_specs
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import DEFAULT, PlanningConfig, PlanningError
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario

SC = Scenario(agents=2, budget=0.5)


def tiny(path, planning=None, seed=0):
    torch.manual_seed(seed)
    cfg = PolicyConfig.tiny()
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg, planning=planning)
    return path


def episode(planners, seed=3):
    return run_episode(SC, seed, planners, "p").record


def test_planning_round_trips_through_config_json(tmp_path):
    want = PlanningConfig(candidates=16, virtual="mean", execute_waypoints=3)
    tiny(tmp_path / "ck", want)
    meta = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert meta["planning"] == {"candidates": 16, "virtual": "mean", "execute_waypoints": 3,
                                "sampler": "ddpm", "steps": None, "eta": 0.0,
                                "warm_candidates": 0, "warm_level": 10, "kernels": "conv",
                                "intent": "samples", "peer_intents": "fused",
                                "peer_plans": "scored", "random_candidates": 0, "hold": 0,
                                "refine": 0, "elite": 8, "stride": "free",
                                "precision": "double", "keep_plan": 0, "blind": "none",
                                "belief_seen": "own", "beyond_budget": "kept"}
    assert load_checkpoint(tmp_path / "ck").planning == want
    # No block: the paper's setting, and no block is written for it.
    tiny(tmp_path / "old")
    assert "planning" not in json.loads((tmp_path / "old" / "config.json").read_text())
    assert load_checkpoint(tmp_path / "old").planning == DEFAULT == PlanningConfig(
        candidates=5, virtual="zero", execute_waypoints=2)


@pytest.mark.parametrize(("block", "reason"), [
    ({"candidates": 0}, "candidates must be an integer >= 1"),
    ({"candidates": 2.5}, "candidates must be an integer >= 1"),
    ({"virtual": "median"}, "virtual must be one of zero, mean"),
    ({"sampler": "ddim2"}, "sampler must be one of ddpm, ddim"),
    ({"steps": 3}, "sampler 'ddpm' runs all 6 denoising steps"),
    ({"sampler": "ddim", "steps": 7}, "steps=7 exceeds the checkpoint's 6 denoising steps"),
    ({"sampler": "ddim", "eta": 1.5}, "eta must be a number in [0, 1]"),
    ({"execute_waypoints": 9}, "exceeds the policy's horizon of 8"),
    ({"candidate": 5}, "unknown keys ['candidate']"),
    ({"kernels": "onnx"}, "kernels must be one of conv, gemm"),
    ({"stride": "long"}, "stride must be one of free, spacing"),
    ({"blind": "truth"}, "blind must be one of none, mean, std"),
])
def test_invalid_planning_is_refused_with_the_reason(tmp_path, block, reason):
    tiny(tmp_path / "ck")
    meta = json.loads((tmp_path / "ck" / "config.json").read_text())
    meta["planning"] = {**DEFAULT.to_dict(), **block}
    (tmp_path / "ck" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="bad planning settings") as e:
        load_checkpoint(tmp_path / "ck")
    assert reason in str(e.value)


def test_settings_that_do_not_fit_the_model_are_never_saved(tmp_path):
    cfg = PolicyConfig.tiny()
    with pytest.raises(PlanningError, match="steps=3"):
        save_checkpoint(tmp_path / "w", encoder=ObservationEncoder(cfg),
                        denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                        planning=PlanningConfig(steps=3))
    with pytest.raises(PlanningError, match="candidates"):
        PlanningConfig(candidates=0)


def test_spec_grammar():
    assert split_options("aid:/x/y@candidates=16,virtual=mean") == (
        "aid:/x/y", {"candidates": "16", "virtual": "mean"})
    assert parse_spec("diffusion-ft@candidates=16") == ("diffusion-ft", None)
    assert split_specs("greedy,diffusion-ft@candidates=16,virtual=mean,aid,rigtree") == [
        "greedy", "diffusion-ft@candidates=16,virtual=mean", "aid", "rigtree"]
    for bad, why in [("greedy@candidates=3", "takes no planning options"),
                     ("aid@cand=3", "unknown planning option 'cand'"),
                     ("aid@candidates=many", "is not an integer"),
                     ("aid@virtual=median", "virtual must be one of"),
                     ("aid@candidates=0", "candidates must be an integer >= 1"),
                     ("aid@candidates", "is not KEY=VALUE")]:
        with pytest.raises(ValueError, match=why):
            parse_spec(bad)


def test_override_changes_the_decisions_and_nothing_else(tmp_path):
    ck = tiny(tmp_path / "ck")
    policy = load_checkpoint(ck)
    plain = episode([DiffusionPlanner(policy) for _ in range(2)])
    same = episode([make_planner(f"diffusion:{ck}@candidates=5,virtual=zero")
                    for _ in range(2)])
    assert same["paths"] == plain["paths"] and same["final_trace"] == plain["final_trace"]
    planners = [make_planner(f"diffusion:{ck}@candidates=3,virtual=mean") for _ in range(2)]
    assert planners[0].policy.version == policy.version  # the same weights
    other = episode(planners)
    assert other["paths"] != plain["paths"]
    assert other["trace_curve"][0] == plain["trace_curve"][0]  # the same world and start
    # The same settings stored in a checkpoint plan exactly as the override does.
    ck3 = tiny(tmp_path / "ck3", PlanningConfig(candidates=3, virtual="mean"))
    stored = episode([make_planner(f"diffusion:{ck3}") for _ in range(2)])
    assert stored["paths"] == other["paths"]


def test_swap_brings_the_planning_settings(tmp_path):
    planner = make_planner(f"diffusion:{tiny(tmp_path / 'a')}")
    assert (planner.candidates, planner.virtual) == (5, "zero")
    planner.swap(load_checkpoint(tiny(tmp_path / "b", PlanningConfig(16, "mean"), seed=1)))
    assert (planner.candidates, planner.virtual) == (16, "mean")
    pinned = make_planner(f"diffusion:{tmp_path / 'a'}@candidates=7")
    pinned.swap(load_checkpoint(tmp_path / "b"))
    assert (pinned.candidates, pinned.virtual) == (7, "mean")  # the spec's override stays


def aid(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_bad_planning_option_is_one_line_naming_it(tmp_path):
    r = aid("bench", "--planners", "greedy,diffusion-ft@candidates=0", "--seeds", "0")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--planners" in lines[0] and "candidates" in lines[0]
    r = aid("bench", "--planners", "diffusion-ft@steps=10", "--seeds", "0")
    assert r.returncode == 2 and "steps=10" in r.stderr


@pytest.mark.slow
def test_collect_with_greedy_as_the_expert_feeds_bc(tmp_path):
    data, out = tmp_path / "data", tmp_path / "bc"
    r = aid("collect", "--expert", "greedy", "--seeds", "1000-1001", "--agents", "2",
            "--budget", "0.6", "--workers", "1", "--out", str(data))
    assert r.returncode == 0, r.stderr
    assert json.loads((data / "config.json").read_text())["expert"] == "greedy"
    from trainer.expert_data import ExpertData

    d = ExpertData.load(data)
    assert len(d) == 2 * 2 * 3 and d.actions.shape[1:] == (8, 2)  # 0.6 / 0.2 per decision
    # A greedy step is 0.2 long: two 0.1 deltas a decision.
    assert np.allclose(np.linalg.norm(d.actions[0, :2], axis=1), 0.1, atol=1e-6)
    r = aid("train", "bc", "--data", str(data), "--out", str(out), "--preset", "tiny",
            "--steps", "1000", "--batch", "4", "--eval-every", "500", "--eval-seeds", "100",
            "--planning", "candidates=3,virtual=mean", "--max-minutes", "0.0001")
    assert r.returncode == 0, r.stderr
    # Out of time after one step: that step is still checkpointed and evaluated.
    assert len((out / "train_log.csv").read_text().splitlines()) == 2
    cfg = json.loads((out / "best" / "config.json").read_text())
    assert cfg["training"]["expert"] == "greedy" and cfg["training"]["samples"] == len(d)
    assert cfg["planning"]["candidates"] == 3 and cfg["planning"]["virtual"] == "mean"
    r = aid("train", "bc", "--data", str(data), "--out", str(out), "--preset", "tiny",
            "--planning", "virtual=median")
    assert r.returncode == 2 and "--planning" in r.stderr


def test_dppo_rollouts_plan_in_the_checkpoints_scoring(tmp_path):
    from trainer.dppo.core import DPPOConfig
    from trainer.dppo.rollout import RolloutPlanner, collect_episode

    policy = load_checkpoint(tiny(tmp_path / "ck", PlanningConfig(candidates=3, virtual="mean")))
    planner = RolloutPlanner(policy, DPPOConfig())
    assert (planner.candidates, planner.virtual) == (3, "mean")
    pay = collect_episode(policy, SC, 5000, DPPOConfig())
    default = collect_episode(load_checkpoint(tiny(tmp_path / "d")), SC, 5000, DPPOConfig())
    assert pay["final_trace"] != default["final_trace"]


def test_intent_ablations_change_what_is_published_and_what_is_seen(tmp_path):
    """intent=path publishes the chosen path's Gaussian; peer_intents=ignored plans as if no
    peer had published one (the same draws, so the same plan as an agent with no peers'
    intents, while the scoring still sees their planned waypoints)."""
    from agent_node.core.intent import fit_intent
    from agent_node.core.planner import Observation
    from belief_service.core.field import Environment, new_belief

    ck = tiny(tmp_path / "ck", PlanningConfig(candidates=4, virtual="mean"))
    env = Environment.make(SC, 3)
    peer = fit_intent(np.array([[0.2, 0.2], [0.8, 0.7]]), np.zeros((0, 2)))
    def plan(spec, peers):
        p = make_planner(spec)
        p.reset(SC, 3, 0)
        return p.plan(Observation(position=env.start.copy(), remaining=0.5, distance=0.0,
                                  residual=0.0, belief=new_belief(SC), roadmap=env.roadmap,
                                  peers=peers))
    path_only = plan(f"diffusion:{ck}@intent=path", {1: peer})
    assert np.allclose(path_only.intent.mean, path_only.path.mean(axis=0))
    samples = plan(f"diffusion:{ck}", {1: peer})
    assert not np.allclose(samples.intent.mean, samples.path.mean(axis=0))
    ignored = plan(f"diffusion:{ck}@peer_intents=ignored", {1: peer})
    alone = plan(f"diffusion:{ck}", {})
    assert np.array_equal(ignored.path, alone.path)
    # peer_plans=ignored scores as if the peer had planned nothing.
    busy = fit_intent(np.array([[0.2, 0.2]]), np.array([[0.3, 0.3], [0.35, 0.3]]))
    idle = fit_intent(np.array([[0.2, 0.2]]), np.zeros((0, 2)))  # the same Gaussian
    deaf = plan(f"diffusion:{ck}@peer_plans=ignored", {1: busy})
    assert deaf.info["best_trace"] == plan(f"diffusion:{ck}", {1: idle}).info["best_trace"]
    assert plan(f"diffusion:{ck}", {1: busy}).info["best_trace"] != deaf.info["best_trace"]
    mixed = plan(f"diffusion:{ck}@random_candidates=6", {1: peer})
    assert mixed.info["candidates"] == 4 + 6
    with pytest.raises(ValueError, match="peer_intents must be one of fused, ignored"):
        parse_spec(f"diffusion:{ck}@peer_intents=maybe")


def test_blind_hides_one_input_and_leaves_the_others():
    from agent_node.policy.observation import Frame, blind_frame

    rng = np.random.default_rng(0)
    frame = Frame(rng.random((7, 5)).astype(np.float32),
                  np.array([0.2, 0.9, 1.7, 0.4], dtype=np.float32))
    for what, col in (("mean", 2), ("std", 3)):
        out = blind_frame(frame, what, budget=3.0)
        assert np.allclose(out.node_feats[:, col], frame.node_feats[:, col].mean())
        others = [c for c in range(5) if c != col]
        assert np.array_equal(out.node_feats[:, others], frame.node_feats[:, others])
        assert np.array_equal(out.agent_feats, frame.agent_feats)
    budget, centre = blind_frame(frame, "budget", 3.0), blind_frame(frame, "position", 3.0)
    assert list(budget.agent_feats) == pytest.approx([0.2, 0.9, 1.5, 0.4])
    assert list(centre.agent_feats) == pytest.approx([0.5, 0.5, 1.7, 0.4])
    assert np.array_equal(blind_frame(frame, "previous", 3.0).node_feats, frame.node_feats)


def test_blind_previous_encodes_one_frame_twice(tmp_path):
    """With blind=previous the network sees frame t where frame t-1 goes: the condition's
    halves are equal at every decision, not only the first."""
    ck = tiny(tmp_path / "ck", PlanningConfig(candidates=4, virtual="mean"))
    planners = [make_planner(f"diffusion:{ck}@blind=previous") for _ in range(2)]
    conds = []
    for p in planners:
        cond = p._condition
        p._condition = lambda *a, cond=cond: conds.append(cond(*a)) or conds[-1]
    episode(planners)
    assert len(conds) > 4
    assert all(torch.equal(*c.chunk(2, dim=-1)) for c in conds)
    assert episode([make_planner(f"diffusion:{ck}") for _ in range(2)])["final_trace"] != \
        episode([make_planner(f"diffusion:{ck}@blind=previous") for _ in range(2)])["final_trace"]


def test_stride_spacing_walks_the_networks_headings_at_the_measurement_spacing(tmp_path):
    """Each candidate step keeps the drawn heading at the spacing's length, reflected at
    the map's edges; the chosen path's first step points the way the drawn one did."""
    ck = tiny(tmp_path / "ck", PlanningConfig(candidates=16, virtual="mean"))
    free, walked = make_planner(f"diffusion:{ck}"), make_planner(f"diffusion:{ck}@stride=spacing")
    rec = {}
    for name, p in (("free", free), ("walked", walked)):
        p.reset(SC, 3, 0)
        rec[name] = episode([p, make_planner("greedy")])
    from agent_node.core.planner import Observation
    from belief_service.core.field import Environment, new_belief

    env = Environment.make(SC, 3)
    for start in (np.array([0.5, 0.5]), np.array([0.02, 0.5])):  # the middle, an edge
        obs = Observation(position=start, remaining=0.5, distance=0.0, residual=0.0,
                          belief=new_belief(SC), roadmap=env.roadmap, peers={})
        for p in (free, walked):
            p.reset(SC, 3, 0)
        way_free, _ = free.sample_paths(obs)
        way, _ = walked.sample_paths(obs)
        pts = np.concatenate([np.repeat(start[None, None], 16, 0), way], axis=1)
        steps = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
        # a chord across a reflection is shorter than the step walked to the edge and back
        assert (steps <= SC.spacing + 1e-12).all() and (way >= 0).all() and (way <= 1).all()
        assert np.isclose(steps, SC.spacing).mean() > 0.5
        d_free, d = way_free[:, 0] - start, way[:, 0] - start
        if start[0] == 0.5:  # no first step reaches an edge from the middle
            assert np.allclose(steps[:, 0], SC.spacing)
            assert np.allclose(np.arctan2(d[:, 1], d[:, 0]),
                               np.arctan2(d_free[:, 1], d_free[:, 0]))
    assert rec["free"]["final_trace"] != rec["walked"]["final_trace"]


def test_keep_plan_scores_the_last_plans_rest_again(tmp_path):
    """keep_plan=K adds K walks from the last chosen path's unwalked rest (the first keeps
    all of it) to every decision after the first; K=0 plans as before, draw for draw."""
    ck = tiny(tmp_path / "ck", PlanningConfig(candidates=16, virtual="mean"))
    kept = make_planner(f"diffusion:{ck}@keep_plan=3")
    decisions = []
    run_episode(SC, 3, [kept, make_planner("greedy")], "p",
                on_decision=lambda i, obs, plan: decisions.append((i, obs.position, plan)))
    mine = [(pos, plan) for i, pos, plan in decisions if i == 0]
    assert len(mine) > 2 and mine[0][1].info["candidates"] == 16
    ta = kept.execute_waypoints
    for (_, plan0), (pos1, plan1) in zip(mine, mine[1:], strict=False):
        assert np.allclose(pos1, plan0.path[ta - 1])  # it stands where the plan left it
        assert plan1.info["candidates"] == 16 + 3
    where, rest = kept.kept  # what the next decision would walk on from
    assert np.array_equal(where, mine[-1][1].path[ta - 1])
    assert np.array_equal(rest, mine[-1][1].path[ta:])
    same = [episode([make_planner(f"diffusion:{ck}{o}"), make_planner("greedy")])["final_trace"]
            for o in ("", "@keep_plan=0")]
    assert same[0] == same[1]


def test_warm_walks_keep_a_prefix_of_the_rest_and_walk_on_at_the_step():
    from agent_node.planners.shoot import warm_walks

    rest = np.array([[0.5, 0.6], [0.5, 0.7], [0.5, 0.8]])
    way = warm_walks(np.random.default_rng(0), np.array([0.5, 0.5]), rest, 6, 8, 0.1)
    assert way.shape == (6, 8, 2) and np.array_equal(way[0, :3], rest)
    pts = np.concatenate([np.repeat(np.array([[[0.5, 0.5]]]), 6, 0), way], axis=1)
    steps = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
    # a chord across a reflection at the edge is shorter than the step walked
    assert (steps <= 0.1 + 1e-12).all() and np.isclose(steps, 0.1).mean() > 0.8
    assert (way >= 0).all() and (way <= 1).all()
    for w in way:  # every walk starts with a prefix of the rest
        assert np.allclose(w[0], rest[0])


def test_within_budget_keeps_the_reachable_prefix_and_the_first_waypoint():
    from agent_node.core.planner import within_budget

    path = np.array([[0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.4, 0.0]])
    start = np.zeros(2)
    assert np.array_equal(within_budget(start, path, 0.25), path[:2])
    assert np.array_equal(within_budget(start, path, 0.4), path)
    assert np.array_equal(within_budget(start, path, 0.01), path[:1])  # walked towards, cut


def test_beyond_budget_cut_hands_peers_only_waypoints_the_agent_can_reach(tmp_path):
    """beyond_budget=cut: every plan handed back ends within the remaining budget, so the
    rest a peer scores on holds no waypoint the agent cannot walk to; near the end of the
    budget a plan is shorter than the horizon. "kept" (the default) plans as before."""
    ck = tiny(tmp_path / "ck", PlanningConfig(candidates=8, virtual="mean"))
    decisions = []
    run_episode(SC, 3, [make_planner(f"diffusion:{ck}@beyond_budget=cut"), make_planner("greedy")],
                "p", on_decision=lambda i, obs, plan: decisions.append((i, obs, plan)))
    mine = [(obs, plan) for i, obs, plan in decisions if i == 0]
    horizon = 8
    for obs, plan in mine:
        pts = np.vstack([obs.position[None], plan.path])
        cum = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
        assert (cum[1:] <= obs.remaining + 1e-9).all() and len(plan.path) >= 1
    assert any(len(plan.path) < horizon for _, plan in mine)  # the budget cut some plan
    seen = [obs.peers[0] for i, obs, _ in decisions if i == 1 and 0 in obs.peers
            and len(obs.peers[0].waypoints)]
    assert seen
    for it in seen:  # the rest the peer scores on spans no more than what is left to walk
        along = np.linalg.norm(np.diff(it.waypoints, axis=0), axis=1).sum()
        assert along <= SC.budget - it.distance + 1e-9
    same = [episode([make_planner(f"diffusion:{ck}{o}"), make_planner("greedy")])["final_trace"]
            for o in ("", "@beyond_budget=kept")]
    assert same[0] == same[1]
