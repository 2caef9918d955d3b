"""IntentMAIPP: the pointer network's masks and paths, the planner, its checkpoints, PPO
(log-probabilities, the first minibatch, a learning test), and a killed and resumed
`aid train ppo` over zenoh. Tiny real models throughout; no mocks.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from procs import acknowledged_ids, kill_mid_iteration

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner, parse_spec
from agent_node.planners.intentmaipp import IntentMAIPPPlanner
from agent_node.policy import CheckpointError
from agent_node.policy.observation import laplacian_encoding
from agent_node.policy.pointer import NEG, PointerConfig, PointerNet, RoadmapTables, walk
from agent_node.policy.pointer_checkpoint import load_pointer, save_pointer
from belief_service.core.field import Roadmap
from belief_service.core.scenario import Scenario
from trainer.ppo.core import Batch, Learner, PPOConfig
from trainer.ppo.rollout import batch_from_payloads, check_payload, collect_episode

ROOT = Path(__file__).resolve().parent.parent
SC = Scenario(agents=2, budget=0.5)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def tiny_checkpoint(path: Path, seed: int = 0, **cfg) -> Path:
    torch.manual_seed(seed)
    save_pointer(path, PointerNet(PointerConfig(**{**PointerConfig.tiny().to_dict(), **cfg})))
    return path


def toy_tables(n: int = 12, k: int = 5, seed: int = 0) -> tuple[Roadmap, RoadmapTables]:
    rng = np.random.default_rng(seed)
    rm = Roadmap.sample(rng, np.array([0.5, 0.5]), n - 1, k)
    return rm, RoadmapTables.build(rm.nodes, rm.neighbors)


def run_walk(net, rm, tables, current, remaining, rows, feats=None, paths=None, gen=None):
    N = len(rm.nodes)
    feats = torch.rand(1, N, 5) if feats is None else feats
    enc = torch.from_numpy(laplacian_encoding(rm))[None]
    H, g = net.encode(feats, enc)
    z = torch.zeros(rows, net.cfg.embed_dim)
    return walk(net, H.expand(rows, -1, -1), g.expand(rows, -1),
                torch.from_numpy(tables.dist)[None], torch.from_numpy(tables.neighbors)[None],
                torch.zeros(rows, dtype=torch.long), torch.full((rows,), current),
                torch.full((rows,), float(remaining)), 0.4, (z, z.clone()), paths=paths,
                generator=gen)


# --------------------------------------------------------------------------- the pointer
def test_pointer_never_chooses_a_masked_neighbour():
    """Budget: over 400 sampled paths no hop leaves the budget; the current node, listed
    among its own neighbours here on purpose, is never chosen; masked logits are NEG.
    With no neighbour in budget the first hop is forced to the nearest (log-prob 0)."""
    rm, t = toy_tables()
    nb = t.neighbors.copy()
    cur = rm.start_index
    nb[cur, 0] = cur  # the current node among its neighbours: it must still be masked
    t = RoadmapTables(t.nodes, nb, t.dist)
    d = t.dist[cur, nb[cur]]
    budget = float(np.sort(d[1:])[2]) + 1e-4  # three neighbours in budget, the rest not
    net = PointerNet(PointerConfig.tiny()).eval()
    with torch.no_grad():
        w = run_walk(net, rm, t, cur, budget, 400, gen=torch.Generator().manual_seed(1))
        H, g = net.encode(torch.rand(1, len(rm.nodes), 5),
                          torch.from_numpy(laplacian_encoding(rm))[None])
        logits, valid, _, _ = net.step(
            H, g, torch.from_numpy(t.dist)[None], torch.from_numpy(nb)[None],
            torch.zeros(1, dtype=torch.long), torch.tensor([cur]), torch.tensor([budget]),
            0.4, (torch.zeros(1, 16), torch.zeros(1, 16)))
    ok = (d < budget) & (nb[cur] != cur)
    assert ok.sum() == 3 and valid[0].numpy().tolist() == ok.tolist()
    assert (logits[0][~valid[0]] == NEG).all()
    first = w.paths[:, 0].numpy()
    assert set(first) <= set(nb[cur][ok]) and len(set(first)) == 3  # all three get chosen
    for p in w.paths.numpy():  # every later hop within the budget left
        at, left = cur, budget
        for node in p[p >= 0]:
            assert node != at and node in nb[at]
            left -= t.dist[at, node]
            assert left > 0
            at = node
    # no neighbour in budget: the nearest, forced
    with torch.no_grad():
        w = run_walk(net, rm, t, cur, float(d[1:].min()) / 2, 20)
    nearest = nb[cur][1:][np.argmin(d[1:])]
    assert (w.paths[:, 0].numpy() == nearest).all() and (w.paths[:, 1:] == -1).all()
    assert torch.equal(w.logp, torch.zeros(20))


def test_sampled_paths_have_at_most_five_hops_along_roadmap_edges(tmp_path):
    """In real episodes: every decision's chosen path has 1-5 hops, each along a kNN edge
    from the node before it, starting at the agent's node; the executed hop is the first."""
    policy = load_pointer(tiny_checkpoint(tmp_path / "ck"))
    planners = [IntentMAIPPPlanner(policy, record="best") for _ in range(2)]
    seen = []
    rec = run_episode(Scenario(agents=2, budget=1.0), 3, planners,
                      on_decision=lambda i, obs, plan: seen.append((obs, plan))).record
    assert len(seen) > 10 and not rec["stuck_agents"]
    for obs, plan in seen:
        rm, info = obs.roadmap, plan.info["ppo"]
        path = info["path"]
        hops = path[path >= 0]
        assert 1 <= len(hops) <= 5 and (path[len(hops):] == -1).all()
        assert np.allclose(rm.nodes[info["current"]], obs.position)
        at = info["current"]
        for node in hops:
            assert node in rm.neighbors[at]
            at = node
        assert np.allclose(plan.path, rm.nodes[hops])
        assert np.isclose(plan.execute, np.linalg.norm(rm.nodes[hops[0]] - obs.position))


# --------------------------------------------------------------------------- planner, ckpt
def test_planner_spec_options_and_checkpoint_refusals(tmp_path):
    ck = tiny_checkpoint(tmp_path / "ck")
    assert parse_spec(f"intentmaipp:{ck}@virtual=mean") == ("intentmaipp", str(ck))
    p = make_planner(f"intentmaipp:{ck}@virtual=mean,candidates=4")
    assert p.planning.virtual == "mean" and p.planning.candidates == 4
    with pytest.raises(ValueError, match="execute_waypoints=9 exceeds the 5 hops"):
        make_planner(f"intentmaipp:{ck}@execute_waypoints=9")
    # the same weights and seed give the same episode; the other virtual mode another
    a = run_episode(SC, 7, [make_planner(f"intentmaipp:{ck}") for _ in range(2)]).record
    b = run_episode(SC, 7, [make_planner(f"intentmaipp:{ck}") for _ in range(2)]).record
    assert a["final_trace"] == b["final_trace"] and a["paths"] == b["paths"]
    cfg = json.loads((ck / "config.json").read_text())
    (ck / "config.json").write_text(json.dumps({**cfg, "weights_sha256": "0" * 64}))
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        load_pointer(ck)
    (ck / "config.json").write_text(json.dumps({**cfg, "kind": None}))
    with pytest.raises(CheckpointError, match="not an intentmaipp checkpoint"):
        load_pointer(ck)
    (ck / "config.json").write_text(json.dumps({**cfg, "pointer": {**cfg["pointer"],
                                                                   "embed_dim": 15}}))
    with pytest.raises(CheckpointError, match="not divisible"):
        load_pointer(ck)


# --------------------------------------------------------------------------- PPO
@pytest.mark.parametrize("action", ["sampled", "best"])
def test_trainer_recomputes_the_workers_log_probabilities(tmp_path, action):
    """The rollout's log-probability of each action (the walked hop drawn from the
    pointer, or the best of 8 sampled paths; LSTM state carried across decisions) equals
    the trainer's recomputation from the payload, and the first PPO minibatch of every
    iteration has ratio 1 and approx-KL 0, also after the network has moved."""
    policy = load_pointer(tiny_checkpoint(tmp_path / "ck"))
    payloads = [collect_episode(policy, SC, s, PPOConfig(action=action))
                for s in (5000, 5001)]
    for p in payloads:
        check_payload(p, 5)
    batch = batch_from_payloads(payloads)
    hops = (batch.paths >= 0).sum(axis=1)
    assert (hops == 1).all() if action == "sampled" else (hops > 1).any()
    learner = Learner(policy.net, PPOConfig(minibatch=16, epochs=3, lr=3e-3), SC.mu_th)
    T = learner.tensors(batch)
    shared = {k: T.pop(k) for k in ("pos_enc", "dist", "neighbors")}
    with torch.no_grad():
        lp, _, _ = learner.evaluate(np.arange(len(batch)), T, shared)
    assert torch.allclose(lp, torch.from_numpy(batch.logprobs), atol=1e-5)
    assert (batch.logprobs < 0).any()  # real choices, not only forced moves
    rng = np.random.default_rng(0)
    for _ in range(2):
        st = learner.update(batch, 0, rng)
        assert st["first_ratio_dev"] == 0 and st["first_approx_kl"] == 0
        assert st["minibatches"] == 3 * int(np.ceil(len(batch) / 16))
    assert st["approx_kl"] > 0 and st["ratio_max"] > 1  # the network moved between them
    assert st["logprob_gap"] > 0  # the worker's log-probs are the old network's now


def test_the_trainer_gate_refuses_malformed_rollouts(tmp_path):
    policy = load_pointer(tiny_checkpoint(tmp_path / "ck"))
    good = collect_episode(policy, SC, 5000, PPOConfig())
    for key, value, why in (("paths", good["paths"] + 10_000, "outside"),
                            ("rewards", good["rewards"][:-1], "rows"),
                            ("dones", np.zeros_like(good["dones"]), "end a trajectory")):
        with pytest.raises(ValueError, match=why):
            check_payload({**good, key: value}, 5)
    with pytest.raises(ValueError, match="lacks"):
        check_payload({k: v for k, v in good.items() if k != "h"}, 5)
    with pytest.raises(ValueError, match="reward"):
        PPOConfig(reward="dense")
    r = subprocess.run([sys.executable, "-m", "launcher.cli", "train", "ppo", "--out",
                        str(tmp_path / "x"), "--scale", "huge"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "--scale" in r.stderr and "huge" in r.stderr


def test_a_tiny_policy_learns_to_move_to_the_node_that_pays():
    """A one-hop bandit on a toy roadmap: one neighbour of the start pays 1, the others 0;
    which one changes per decision and is marked only by its GP-mean feature. PPO must
    raise the probability of the paying node from ~1/5 to over 0.8."""
    rm, t = toy_tables(n=12, k=5, seed=2)
    cur = rm.start_index
    N, B = len(rm.nodes), 128
    net = PointerNet(PointerConfig(embed_dim=16, n_heads=2, n_layers=1, ff_dim=32, hops=1))
    learner = Learner(net, PPOConfig(lr=3e-3, minibatch=64, epochs=4), 0.4)
    enc = laplacian_encoding(rm)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)

    def play():
        target = rng.choice(rm.neighbors[cur], size=B)
        feats = np.zeros((B, N, 5), np.float32)
        feats[np.arange(B), target, 2] = 1.0  # the paying node's GP mean
        z = torch.zeros(B, 16)
        with torch.no_grad():
            H, g = net.encode(torch.from_numpy(feats), torch.from_numpy(enc).expand(B, -1, -1))
            w = walk(net, H, g, torch.from_numpy(t.dist)[None],
                     torch.from_numpy(t.neighbors)[None], torch.zeros(B, dtype=torch.long),
                     torch.full((B,), cur), torch.full((B,), 10.0), 0.4, (z, z.clone()),
                     generator=gen)
        hit = (w.paths[:, 0].numpy() == target).astype(np.float64)
        return feats, w, hit

    start = np.mean([play()[2].mean() for _ in range(3)])
    for _ in range(15):
        feats, w, hit = play()
        batch = Batch(node_feats=feats, current=np.full(B, cur), remaining=np.full(B, 10.0),
                      h=np.zeros((B, 16), np.float32), c=np.zeros((B, 16), np.float32),
                      paths=w.paths.numpy(), logprobs=w.logp.numpy(), rewards=hit,
                      dones=np.ones(B, bool), episode=np.zeros(B, np.int64),
                      pos_enc=enc[None], tables=[t])
        learner.update(batch, 0, rng)
    end = np.mean([play()[2].mean() for _ in range(3)])
    assert start < 0.4 and end > 0.8, (start, end)


# --------------------------------------------------------------------------- the bus
def aid_ppo(out: Path, init: Path, *args: str, popen: bool = False):
    cmd = [sys.executable, "-m", "launcher.cli", "train", "ppo", "--init", str(init), "--out",
           str(out), "--port", "auto", "--agents", "2", "--threads", "1", *args]
    if popen:
        return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def history(out: Path) -> list[dict]:
    st = torch.load(out / "train_state.pt", weights_only=True)
    return json.loads(st["meta"])["history"]


@pytest.mark.slow
def test_killed_and_resumed_training_loses_no_acknowledged_rollout(tmp_path):
    """SIGKILL the trainer mid-iteration: the rollouts it acknowledged are on disk, the
    resumed run uses them (same ids) instead of collecting those seeds again, runs every
    seed once and in order, and writes a loadable intentmaipp checkpoint with its record."""
    init, out = tiny_checkpoint(tmp_path / "ck"), tmp_path / "run"
    args = ("--workers", "1", "--iterations", "2", "--episodes-per-iter", "3",
            "--eval-seeds", "none", "--budget", "0.4")
    proc = aid_ppo(out, init, *args, popen=True)
    kept = kill_mid_iteration(proc, out / "rollouts" / "it00000")
    assert len(kept) == 2, "the kill was meant to land mid-iteration"

    r = aid_ppo(out, init, *args, "--resume")
    assert r.returncode == 0, r.stderr + r.stdout
    hist = history(out)
    assert [h["iteration"] for h in hist] == [0, 1, 2]
    assert acknowledged_ids(kept) <= set(hist[1]["rollouts"])  # acknowledged, so kept
    assert hist[1]["seeds"] == list(range(5000, 5003)) and hist[1]["episodes"] == 3
    assert hist[2]["seeds"] == list(range(5003, 5006))
    rows = list(csv.DictReader(open(out / "train_log.csv")))
    assert [int(x["iteration"]) for x in rows] == [0, 1, 2]  # no row twice
    for row in rows[1:]:
        assert float(row["first_ratio_dev"]) == 0 and float(row["first_approx_kl"]) == 0
        assert float(row["logprob_gap"]) < 1e-4  # workers' log-probs match the trainer's
    ck = load_pointer(out / "last")
    tr = ck.meta["training"]
    assert tr["method"] == "ppo" and tr["iterations"] == 2 and tr["episodes"] == 6
    assert tr["decisions"] == sum(h["decisions"] for h in hist[1:]) and tr["scale"] == "cpu"


@pytest.mark.slow
def test_aid_run_with_intentmaipp_agents_and_a_swap(tmp_path):
    """On the bus: two intentmaipp agents beside a greedy one; agent 0 swaps to another
    intentmaipp checkpoint and plans with it, agent 1 refuses a diffusion checkpoint (the
    wrong kind, with the reason) and keeps its weights."""
    from agent_node.policy import ObservationEncoder, PolicyConfig, save_checkpoint
    from agent_node.policy.unet import ConditionalUnet1D
    from belief_service.transport.bus import free_port
    from launcher.commands.swap import request_swap
    from launcher.run import RunConfig, run

    a, b = tiny_checkpoint(tmp_path / "a", 0), tiny_checkpoint(tmp_path / "b", 1)
    va, vb = load_pointer(a).version, load_pointer(b).version
    pc = PolicyConfig.tiny()
    save_checkpoint(tmp_path / "diff", encoder=ObservationEncoder(pc),
                    denoiser=ConditionalUnet1D.from_config(pc), config=pc)
    port, team = free_port(), f"im{free_port()}"
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = RunConfig(scenario=Scenario(agents=3, budget=0.8),
                    planners={0: f"intentmaipp:{a}", 1: f"intentmaipp:{a}", 2: "greedy"},
                    seed=2, out=tmp_path / "run", port=port, team=team, timeout=180, live=False)
    replies = {}

    def before_start(t):
        op = t.credential("operator")  # only the operator may swap
        replies["ok"] = request_swap(endpoint, team, 0, str(b), credentials=op)
        replies["wrong"] = request_swap(endpoint, team, 1, str(tmp_path / "diff"),
                                        credentials=op)

    summary = run(cfg, before_start=before_start)
    assert summary["complete"]
    assert replies["ok"].ok and replies["ok"].version == vb != va
    assert not replies["wrong"].ok and "not an intentmaipp checkpoint" in replies["wrong"].reason
    tracks = {i: json.loads((tmp_path / "run" / "agents" / f"agent-{i}.json").read_text())
              for i in (0, 1)}
    assert {d["version"] for d in tracks[0]["decisions"]} == {vb}
    assert {d["version"] for d in tracks[1]["decisions"]} == {va}


def test_a_run_from_a_trained_checkpoint_goes_on_with_new_seeds():
    from trainer.ppo.run import _after_init_seeds

    assert _after_init_seeds({"training": {"seeds": "5000-5399"}}, 5000) == 5400
    assert _after_init_seeds({}, 5000) == 5000  # untrained (or hand-made): the first seed
    assert _after_init_seeds({"training": {"seeds": "5000-5009,6000"}}, 5000) == 6001
    assert _after_init_seeds({"training": {"seeds": "odd"}}, 5000) == 5000
