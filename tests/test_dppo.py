"""DPPO fine-tuning: the loss and update (pure), rollouts, the bus protocol, resume.

Tiny models throughout; the bus tests run the real `aid train dppo` with worker
processes on free ports.
"""

from __future__ import annotations

import copy
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from procs import acknowledged_ids, children_of, kill_mid_iteration

import intent_proto as ip
from agent_node.core.episode import run_episode
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy import (
    DDPM,
    ConditionalUnet1D,
    Critic,
    ObservationEncoder,
    PolicyConfig,
    load_checkpoint,
    save_checkpoint,
)
from belief_service.core.scenario import Scenario
from trainer.dppo import core
from trainer.dppo.inbox import Inbox
from trainer.dppo.rollout import (
    RolloutPlanner,
    batch_from_payloads,
    collect_episode,
    evaluate,
)

ROOT = Path(__file__).resolve().parent.parent
SC = Scenario(agents=2, budget=0.4)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def tiny_checkpoint(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    cfg = PolicyConfig.tiny()
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)
    return path


def ft_policy(path: Path):
    """The pretrained checkpoint with a fine-tuned copy, as the trainer starts it."""
    p = load_checkpoint(path)
    p.ft_denoiser = copy.deepcopy(p.denoiser)
    return p


# --------------------------------------------------------------------------- the MDP's terms
def test_clip_schedule_and_denoising_discount():
    cfg = core.DPPOConfig()
    c = core.clip_coefs(10, cfg)
    assert c[0].item() == pytest.approx(1e-3) and c[-1].item() == pytest.approx(1e-2)
    assert torch.all(c[1:] > c[:-1])
    t = 4 / 9  # exponential interpolation with rate 3
    want = 1e-3 + 9e-3 * (np.exp(3 * t) - 1) / (np.exp(3) - 1)
    assert c[4].item() == pytest.approx(want, rel=1e-5)
    d = core.denoise_discount(10, 0.99)
    assert d[-1].item() == 1.0 and d[0].item() == pytest.approx(0.99**9)


def test_gae_with_terminal_rewards():
    # two trajectories laid end to end: [0, 0, -2] and [0, -1]
    r = np.array([0, 0, -2, 0, -1.0])
    done = np.array([0, 0, 1, 0, 1], bool)
    v = np.array([-1.0, -1.5, -1.8, -0.5, -0.9])
    adv, ret = core.gae(r, v, done, 0.999, 0.95)
    g, lam = 0.999, 0.95
    d2 = -2 - v[2]
    d1 = g * v[2] - v[1]
    d0 = g * v[1] - v[0]
    assert adv[2] == pytest.approx(d2)
    assert adv[1] == pytest.approx(d1 + g * lam * d2)
    assert adv[0] == pytest.approx(d0 + g * lam * (d1 + g * lam * d2))
    assert adv[4] == pytest.approx(-1 - v[4])  # nothing leaks across the boundary
    assert np.allclose(ret, adv + v)


def test_std_floor_units_and_executed_elements():
    model, raw = core.DPPOConfig(), core.DPPOConfig(floor_units="raw")
    assert model.min_std(0.1) == pytest.approx(0.1) and raw.min_std(0.1) == pytest.approx(1.0)
    x, mean = torch.zeros(3, 8, 2), torch.zeros(3, 8, 2)
    std = torch.full((3, 8, 2), 0.1)
    lp = core.element_log_prob(x, mean, std, model, 0.1)
    peak = -np.log(0.1) - 0.5 * np.log(2 * np.pi)
    assert lp.shape == (3,) and lp[0].item() == pytest.approx(peak)
    # raw units: the same density measured per world unit, then clamped at 2
    assert core.element_log_prob(x, mean, std, raw, 0.1)[0].item() == 2.0
    x2 = x.clone()
    x2[:, 2:] = 5.0  # waypoints after the executed T_a = 2 do not enter the log-prob
    assert torch.equal(core.element_log_prob(x2, mean, std, model, 0.1), lp)
    every = core.DPPOConfig(logprob_elements="all")
    assert core.element_log_prob(x2, mean, std, every, 0.1)[0] < lp[0]
    far = core.element_log_prob(x + 100, mean, std, model, 0.1)
    assert far[0].item() == -5.0  # clamped per element


# --------------------------------------------------------------------------- rollouts
def test_rollout_records_the_executed_chain(tmp_path):
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    cfg, scale = core.DPPOConfig(), policy.config.action_scale
    planners = [RolloutPlanner(policy, cfg) for _ in range(SC.agents)]
    seen = []
    run_episode(SC, 5000, planners, on_decision=lambda i, o, p: seen.append((o, p)))
    for obs, plan in seen:
        chain = plan.info["dppo"]["chain"]
        assert chain.shape == (policy.config.ft_steps + 1, 8, 2)
        first = np.clip(obs.position + chain[-1, 0] * scale, 0, 1)
        assert np.allclose(plan.path[0], first, atol=1e-6)  # the action is the chain's end


def test_episode_payload_rewards_and_logprobs(tmp_path):
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    cfg = core.DPPOConfig()
    p = collect_episode(policy, SC, 5001, cfg)
    n = len(p["rewards"])
    assert p["node_feats"].shape == (n, 2, 201, 5) and p["chains"].shape == (n, 4, 8, 2)
    assert p["dones"].sum() == SC.agents and p["dones"][-1]
    assert np.all(p["rewards"][~p["dones"]] == 0) and np.all(p["rewards"][p["dones"]] < 0)
    # agents' trajectories are contiguous; the last agent to finish saw the final trace
    assert np.all(np.diff(p["agent"]) >= 0)
    final = -5 * np.sqrt(p["final_trace"] / p["trace0"])
    assert np.min(np.abs(p["rewards"][p["dones"]] - final)) < 1e-5
    # the trainer's log-probs of the worker's chains agree with the worker's own
    b = batch_from_payloads([p])
    with torch.no_grad():
        lp = core.chain_log_prob(policy.ddpm, policy.ft_denoiser, torch.from_numpy(b.chains),
                                 policy.encoder(b.obs(np.arange(n))), cfg, 0.1)
    assert np.abs(lp.numpy() - b.worker_logprobs).max() < 1e-4


def test_shaped_rewards_sum_to_the_terminal_reward(tmp_path):
    """Per agent, shaped rewards sum to r_f minus the potential at its first decision, and
    each one is the change of -5 sqrt(trace / trace0) since that agent's previous decision."""
    from agent_node.planners import make_planner
    from trainer.dppo.rollout import shaped_rewards, terminal_rewards

    sc = Scenario(agents=3, budget=0.6)
    rec = run_episode(sc, 5003, [make_planner("greedy") for _ in range(3)]).record
    agents = np.array([d["agent"] for d in rec["decisions"]])
    phi = -5 * np.sqrt(np.array([t for _, t in rec["trace_curve"]]) / rec["trace_curve"][0][1])
    r, done = shaped_rewards(rec)
    r_term, done_term = terminal_rewards(rec)
    assert np.array_equal(done, done_term)
    for a in range(3):
        ds = np.flatnonzero(agents == a)
        assert len(ds) > 2
        assert np.isclose(r[ds].sum(), r_term[ds[-1]] - phi[ds[0]], atol=1e-5)
        assert np.allclose(r[ds[1:]], phi[ds[1:] + 1] - phi[ds[:-1] + 1], atol=1e-6)
    # in a DPPO episode the reward changes no sample
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    term = collect_episode(policy, SC, 5002, core.DPPOConfig())
    shaped = collect_episode(policy, SC, 5002, core.DPPOConfig(reward="shaped"))
    assert np.array_equal(term["chains"], shaped["chains"])
    assert np.any(shaped["rewards"][~shaped["dones"]] != 0)


def learner_for(policy, **kw):
    cfg = core.DPPOConfig(**{"minibatch": 4, "epochs": 3, **kw})
    return core.Learner(policy.ddpm, policy.encoder, policy.ft_denoiser, Critic(policy.config),
                        cfg, policy.config.action_scale)


def test_update_first_minibatch_ratio_one_and_warmup(tmp_path):
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    b = batch_from_payloads([collect_episode(policy, SC, s, core.DPPOConfig())
                             for s in (5002, 5003)])
    learner, rng = learner_for(policy), np.random.default_rng(0)
    before = copy.deepcopy(policy.ft_denoiser.state_dict())
    st = learner.update(b, 0, rng)  # warm-up: the critic only
    assert not st["actor_updated"] and st["first_ratio_dev"] == 0 and st["first_approx_kl"] == 0
    assert all(torch.equal(before[k], v) for k, v in policy.ft_denoiser.state_dict().items())
    assert st["v_loss_last_epoch"] < st["v_loss_first_epoch"]
    st = learner.update(b, 2, rng)  # past the warm-up: the actor moves, later minibatches
    assert st["actor_updated"] and st["first_ratio_dev"] == 0 and st["first_approx_kl"] == 0
    assert st["ratio_min"] < 1 or st["ratio_max"] > 1
    assert any(not torch.equal(before[k], v) for k, v in policy.ft_denoiser.state_dict().items())
    assert all(torch.equal(a, c) for a, c in zip(policy.denoiser.state_dict().values(),
                                                 before.values(), strict=True))  # frozen
    n_mb = st["minibatches"]
    assert n_mb == 3 * -(-len(b) // 4) and not st["kl_stop"]  # epochs x minibatches

    # target KL: the first minibatch (KL exactly 0) steps, the second one sees KL > 0 and
    # ends the iteration before its step
    kl_learner = learner_for(policy, target_kl=1e-12, actor_lr=1e-3)
    st = kl_learner.update(b, 2, rng)
    assert st["kl_stop"] and st["minibatches"] == 1


def test_update_with_a_trained_encoder_copy(tmp_path):
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    b = batch_from_payloads([collect_episode(policy, SC, 5005, core.DPPOConfig())])
    ft_enc = copy.deepcopy(policy.encoder)
    cfg = core.DPPOConfig(minibatch=4, epochs=2, critic_warmup=0, actor_lr=1e-3,
                          train_encoder=True)
    learner = core.Learner(policy.ddpm, policy.encoder, policy.ft_denoiser,
                           Critic(policy.config), cfg, 0.1, ft_encoder=ft_enc)
    frozen = copy.deepcopy(policy.encoder.state_dict())
    st = learner.update(b, 0, np.random.default_rng(0))
    assert st["first_ratio_dev"] == 0 and st["first_approx_kl"] == 0
    assert any(not torch.equal(frozen[k], v) for k, v in ft_enc.state_dict().items())
    assert all(torch.equal(frozen[k], v) for k, v in policy.encoder.state_dict().items())


def test_bandit_moves_the_mean_toward_the_optimum():
    """One-step bandit: reward -|executed action - target|^2, the trainer's Learner (loss,
    clips, GAE, critic) and U-Net; the deterministic-sampling mean approaches the target."""
    cfg = PolicyConfig.tiny()
    enc, den = ObservationEncoder(cfg), ConditionalUnet1D.from_config(cfg)
    ft, ddpm = copy.deepcopy(den), DDPM.from_config(cfg)
    dc = core.DPPOConfig(actor_lr=3e-3, critic_lr=1e-2, critic_warmup=0, minibatch=64)
    learner = core.Learner(ddpm, enc, ft, Critic(cfg), dc, cfg.action_scale)
    N, nodes, target = 128, 4, torch.full((2, 2), 0.5)
    obs = dict(node_feats=np.zeros((N, 2, nodes, 5), np.float32),
               agent_feats=np.zeros((N, 2, 4), np.float32), episode=np.zeros(N, int),
               pos_enc=np.zeros((1, nodes, 32), np.float32),
               neighbors=np.tile(np.arange(2), (1, nodes, 1)).astype(np.int32))
    with torch.no_grad():
        cond = enc(core.Batch(chains=None, rewards=None, dones=None, **obs).obs(np.arange(1)))

    def distance() -> float:  # same noise each time: only the policy changes
        g = torch.Generator().manual_seed(123)
        x0 = ddpm.sample(den, cond, 1024, generator=g, ft_model=ft).x0[0, :, :2]
        return float((x0.mean(0) - target).norm())

    g, rng, start = torch.Generator().manual_seed(1), np.random.default_rng(0), distance()
    for it in range(15):
        out = ddpm.sample(den, cond, N, generator=g, ft_model=ft, return_chain=True,
                          min_std=dc.min_std(cfg.action_scale))
        reward = -((out.x0[0, :, :2] - target) ** 2).sum(dim=(-1, -2)).double().numpy()
        batch = core.Batch(chains=out.chain[0, :, -(cfg.ft_steps + 1):].numpy(), rewards=reward,
                           dones=np.ones(N, bool), **obs)
        st = learner.update(batch, it, rng)
        assert st["first_ratio_dev"] == 0
    assert distance() < start - 0.08


# --------------------------------------------------------------------------- evaluation
class Spy(torch.nn.Module):
    """Wraps a U-Net, records the steps k it is called at, optionally adds an offset."""

    def __init__(self, net, offset: float = 0.0):
        super().__init__()
        self.net, self.offset, self.ks = net, offset, set()
        self.horizon, self.action_dim = net.horizon, net.action_dim

    def forward(self, x, k, cond):
        self.ks.update(torch.as_tensor(k).flatten().tolist())
        return self.net(x, k, cond) + self.offset


def test_evaluation_runs_the_fine_tuned_steps(tmp_path, monkeypatch):
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    K, Kft = policy.config.denoise_steps, policy.config.ft_steps
    obs = batch_from_payloads([collect_episode(policy, SC, 5004, core.DPPOConfig())]).obs(
        np.arange(2))
    base = policy.sample_deltas(obs, 3, torch.Generator().manual_seed(0))
    frozen, ft = Spy(policy.denoiser), Spy(policy.ft_denoiser)
    policy.denoiser, policy.ft_denoiser = frozen, ft
    assert torch.equal(policy.sample_deltas(obs, 3, torch.Generator().manual_seed(0)), base)
    assert frozen.ks == set(range(Kft, K)) and ft.ks == set(range(Kft))
    ft.offset = 0.05  # the fine-tuned copy decides the last steps ...
    assert not torch.equal(policy.sample_deltas(obs, 3, torch.Generator().manual_seed(0)), base)
    ft.offset, frozen.offset = 0.0, 0.0
    # ... and a fine-tuned checkpoint saved as the trainer does loads as `diffusion-ft` with
    # its own steps in use: perturbing its ft_denoiser tensors changes the episode.
    ck = load_checkpoint(tmp_path / "ck")
    for name, noise in ((("a"), 0.0), ("b", 0.05)):
        ftd = copy.deepcopy(ck.denoiser)
        with torch.no_grad():
            for prm in ftd.parameters():
                prm.add_(noise * torch.randn_like(prm))
        save_checkpoint(tmp_path / name / "diffusion-ft", encoder=ck.encoder,
                        denoiser=ck.denoiser, ft_denoiser=ftd, critic=Critic(ck.config),
                        config=ck.config, training={"method": "dppo"})
    traces = []
    for name in ("a", "b"):
        monkeypatch.setenv("AID_CHECKPOINTS", str(tmp_path / name))
        planner = DiffusionPlanner.from_spec("diffusion-ft", None)
        assert planner.policy.ft_denoiser is not None and planner.policy.critic is not None
        traces.append(evaluate(planner.policy, SC, [100])["traces"][0])
    plain = evaluate(ck, SC, [100])["traces"][0]
    assert traces[0] == plain  # an unchanged copy reproduces the pretrained policy exactly
    assert traces[1] != plain


# --------------------------------------------------------------------------- bus logic
class StubSession:
    """Enough of a zenoh session for the Inbox: records what it would publish."""

    def __init__(self):
        self.sent = []

    def declare_subscriber(self, key, cb):
        return self

    def declare_publisher(self, key, **kw):
        outer = self

        class Pub:
            def put(self, data):
                outer.sent.append(ip.decode(data, ip.Ack))

            def undeclare(self):
                pass
        return Pub()

    def undeclare(self):
        pass


class Sample:
    def __init__(self, msg):
        self.key_expr = ip.keys.rollout("r", msg.worker)
        self.payload = self
        self.data = ip.encode(msg)

    def to_bytes(self):
        return self.data


def test_inbox_acks_stale_duplicates_and_resume(tmp_path):
    policy = ft_policy(tiny_checkpoint(tmp_path / "ck"))
    pay = collect_episode(policy, SC, 5000, core.DPPOConfig())
    s = StubSession()
    box = Inbox(s, "r", policy.config.ft_steps)
    box.open(3, [5000, 5001], tmp_path / "it")

    def send(**kw):
        box._on_rollout(Sample(ip.Rollout(**{"worker": "w", "seq": 1, "version": 3,
                                             "payload": pay, **kw})))
        return s.sent[-1]

    assert send().accepted and box.missing() == [5001]
    again = send()  # its ack was lost: yes again, counted once
    assert again.accepted and again.reason == "duplicate" and len(box.ids) == 1
    stale = send(seq=2, version=2)
    assert not stale.accepted and stale.reason == "stale"
    assert send(seq=3).reason == "seed-done"  # another worker's copy of a seed we have
    box.open(3, [5000, 5001], tmp_path / "it")  # a restarted trainer reads the disk
    assert box.ids == {"w:1"} and box.missing() == [5001]
    assert send().reason == "duplicate"
    box._on_rollout(Sample(ip.Rollout(worker="w", seq=0, version=0,
                                      payload={"kind": "hello", "have": 2})))
    assert box.lacking(10.0) == ["w"] and box.assign(10.0)
    assert box.assignment() == {"w": [5001]}


# --------------------------------------------------------------------------- end to end
def aid_dppo(out: Path, init: Path, *args: str, popen: bool = False):
    cmd = [sys.executable, "-m", "launcher.cli", "train", "dppo", "--init", str(init), "--out",
           str(out), "--port", "auto", "--agents", "2", "--budget", "0.4", "--threads", "1",
           *args]
    if popen:
        return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def log_rows(out: Path) -> list[dict]:
    return list(csv.DictReader(open(out / "train_log.csv")))


def history(out: Path) -> list[dict]:
    st = torch.load(out / "train_state.pt", weights_only=True)
    return json.loads(st["meta"])["history"]


@pytest.mark.slow
def test_bus_training_with_actor_lr_zero(tmp_path):
    """Rollouts through zenoh: each iteration's first minibatch has ratio exactly 1 and KL
    0; with actor lr 0 the evaluation equals the pretrained checkpoint's exactly while the
    critic's loss falls; seeds are used once, in order."""
    init, out = tiny_checkpoint(tmp_path / "ck"), tmp_path / "run"
    r = aid_dppo(out, init, "--workers", "2", "--iterations", "3", "--episodes-per-iter", "3",
                 "--actor-lr", "0", "--critic-warmup", "0", "--critic-lr", "1e-3",
                 "--eval-every", "1", "--eval-seeds", "100-101", "--reward", "terminal")
    assert r.returncode == 0, r.stderr + r.stdout
    rows = log_rows(out)
    assert [int(x["iteration"]) for x in rows] == [0, 1, 2, 3]
    pretrained = evaluate(load_checkpoint(init), SC, [100, 101])["trace_mean"]
    for row in rows:
        assert float(row["eval_trace"]) == pretrained
    for row in rows[1:]:
        assert float(row["first_ratio_dev"]) == 0 and float(row["first_approx_kl"]) == 0
        assert row["actor_updated"] == "True"
        assert float(row["v_loss_last_epoch"]) < float(row["v_loss_first_epoch"])
        assert float(row["logprob_gap"]) < 1e-4
        assert float(row["agent_return"]) < 0  # terminal rewards only, with --reward given
    hist = history(out)
    assert [s for h in hist[1:] for s in h["seeds"]] == list(range(5000, 5009))
    ck = load_checkpoint(out / "last")
    assert ck.ft_denoiser is not None and ck.critic is not None
    assert ck.meta["training"]["scale"] == "cpu" and ck.meta["training"]["iterations"] == 3
    # the cpu preset's settings, with the flags given on top, are recorded with the weights
    assert ck.meta["training"]["dppo"]["reward"] == "terminal"
    assert ck.meta["training"]["dppo"]["clip_final"] == 0.05
    assert ck.meta["training"]["dppo"]["actor_lr"] == 0.0
    for a, b in zip(ck.denoiser.state_dict().values(), ck.ft_denoiser.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)  # lr 0: the fine-tuned copy never moved
    assert (out / "curves.png").stat().st_size > 0


def spawned_by(pid: int) -> list[int]:
    """The trainer's live workers (started with `--parent <pid>`)."""
    return list(children_of(pid))


@pytest.mark.slow
def test_sigkill_mid_iteration_then_resume_loses_nothing(tmp_path):
    init, out = tiny_checkpoint(tmp_path / "ck"), tmp_path / "run"
    args = ("--workers", "1", "--iterations", "2", "--episodes-per-iter", "5",
            "--eval-seeds", "none", "--budget", "1.0")
    proc = aid_dppo(out, init, *args, popen=True)
    kept = kill_mid_iteration(proc, out / "rollouts" / "it00000")
    assert 2 <= len(kept) < 5, "the kill was meant to land mid-iteration"

    r = aid_dppo(out, init, *args, "--resume")
    assert r.returncode == 0, r.stderr + r.stdout
    hist = history(out)
    assert [h["iteration"] for h in hist] == [0, 1, 2]
    assert acknowledged_ids(kept) <= set(hist[1]["rollouts"])  # acknowledged, so kept
    assert hist[1]["seeds"] == list(range(5000, 5005)) and hist[1]["episodes"] == 5
    assert hist[2]["seeds"] == list(range(5005, 5010))
    assert [int(x["iteration"]) for x in log_rows(out)] == [0, 1, 2]  # no row twice


@pytest.mark.slow
def test_sigterm_stops_trainer_and_workers(tmp_path):
    init, out = tiny_checkpoint(tmp_path / "ck"), tmp_path / "run"
    proc = aid_dppo(out, init, "--workers", "2", "--iterations", "50", "--eval-seeds", "none",
                    popen=True)
    deadline = time.monotonic() + 120
    try:
        while len(spawned_by(proc.pid)) < 2 or not list(out.glob("rollouts/*/*.msg")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        workers = spawned_by(proc.pid)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "--resume" in err
    assert not any(os.path.exists(f"/proc/{pid}") for pid in workers)  # reaped, not orphaned


def test_bad_dppo_arguments_name_the_flag(tmp_path):
    r = aid_dppo(tmp_path / "o", tmp_path / "missing")
    assert r.returncode == 2 and "--init" in r.stderr
    r = aid_dppo(tmp_path / "o", tiny_checkpoint(tmp_path / "ck"), "--floor-units", "feet")
    assert r.returncode == 2 and "--floor-units" in r.stderr
    r = aid_dppo(tmp_path / "o", tmp_path / "ck", "--reward", "dense")
    assert r.returncode == 2 and "--reward" in r.stderr
    r = aid_dppo(tmp_path / "o", tmp_path / "ck", "--clip-base", "0.5")
    assert r.returncode == 2 and "--clip-base" in r.stderr
