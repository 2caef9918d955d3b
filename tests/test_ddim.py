"""The few-step (DDIM) sampler: it is the DDPM chain when it runs all steps with eta = 1,
it samples the right distribution with few steps, checkpoints bring it, and DPPO can
fine-tune its chain (log-probabilities of the worker's chain recomputed by the trainer)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from agent_node.core.episode import run_episode
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from agent_node.policy.config import PolicyConfig
from agent_node.policy.critic import Critic
from agent_node.policy.ddpm import DDPM, ddim_steps
from agent_node.policy.encoder import ObservationEncoder
from agent_node.policy.planning import PlanningConfig, PlanningError
from agent_node.policy.unet import ConditionalUnet1D
from belief_service.core.scenario import Scenario
from trainer.dppo import core
from trainer.dppo.rollout import RolloutPlanner, batch_from_payloads, collect_episode

SC = Scenario(agents=2, budget=0.5)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


class GaussianDenoiser(torch.nn.Module):
    """The exact noise predictor for data x0 ~ N(m, s^2 I): E[eps | x_k] in closed form, so
    a correct sampler must return samples with mean m and std s."""

    def __init__(self, ddpm: DDPM, m: float, s: float):
        super().__init__()
        self.ac, self.m, self.s = ddpm.alphas_cumprod, m, s

    def forward(self, x, k, cond):
        ab = self.ac[k].view(-1, 1, 1)
        return (1 - ab).sqrt() * (x - ab.sqrt() * self.m) / (ab * self.s**2 + 1 - ab)


def test_ddim_steps_are_evenly_spaced_from_pure_noise_to_clean():
    assert ddim_steps(20, 20) == list(range(19, -1, -1))
    assert ddim_steps(20, 5) == [19, 14, 10, 5, 0]
    assert ddim_steps(20, 2) == [19, 0] and ddim_steps(20, 1) == [19]
    for s in range(1, 21):
        ks = ddim_steps(20, s)
        assert len(set(ks)) == s and ks[0] == 19 and ks == sorted(ks, reverse=True)
    with pytest.raises(ValueError, match=r"\[1, 20\]"):
        ddim_steps(20, 21)


def test_ddim_with_every_step_and_eta_one_is_the_ddpm_step():
    """Same mean and std as DDPM's posterior at every step, on a real (tiny) U-Net."""
    cfg = PolicyConfig.tiny()
    ddpm, unet = DDPM.from_config(cfg), ConditionalUnet1D.from_config(cfg).eval()
    x, cond = torch.randn(16, 8, 2), torch.randn(16, cfg.cond_dim)
    with torch.no_grad():
        for k in range(cfg.denoise_steps):
            m1, s1 = ddpm.step_mean_std(unet, x, k, cond)
            m2, s2 = ddpm.ddim_mean_std(unet, x, k, k - 1, cond, eta=1.0)
            assert torch.allclose(m1, m2, atol=1e-5), k
            assert torch.allclose(s1, s2, atol=1e-5), k


@pytest.mark.parametrize(("steps", "eta"), [(20, 1.0), (20, 0.0), (5, 0.0), (2, 0.0)])
def test_ddim_on_a_toy_problem_against_the_ddpm_chain(steps, eta):
    """With the exact denoiser of N(0.3, 0.2^2) and K = 20: DDIM with all 20 steps and
    eta = 1 gives the DDPM chain's mean and spread (n = 8000: standard errors ~0.002);
    every chain keeps the mean; deterministic few-step chains shrink the spread (measured:
    DDPM 0.154, DDIM eta 0 with 20 / 5 / 2 steps 0.168 / 0.126 / 0.074), which is why few
    steps cost candidate diversity."""
    ddpm = DDPM(20, clip_sample=10.0)
    model = GaussianDenoiser(ddpm, m=0.3, s=0.2)
    cond = torch.zeros(1, 1)
    g = torch.Generator().manual_seed(0)
    ref = ddpm.sample(model, cond, 4000, shape=(1, 2), generator=g).x0.flatten()
    out = ddpm.sample(model, cond, 4000, shape=(1, 2), generator=g, sampler="ddim",
                      steps=steps, eta=eta).x0.flatten()
    assert abs(float(ref.mean()) - 0.3) < 0.01 and abs(float(out.mean()) - 0.3) < 0.01
    if (steps, eta) == (20, 1.0):
        assert abs(float(out.std()) - float(ref.std())) < 0.01
    else:
        assert 0.05 < float(out.std()) < 0.19
    if steps < 20:  # fewer deterministic steps, less spread, monotonically
        more = ddpm.sample(model, cond, 4000, shape=(1, 2), generator=g, sampler="ddim",
                           steps=steps * 2, eta=eta).x0.flatten()
        assert float(out.std()) < float(more.std())


def few_step_checkpoint(path, steps=3, eta=0.0, candidates=4, warm=0, warm_level=10):
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=candidates, virtual="mean",
                                            sampler="ddim", steps=steps, eta=eta,
                                            warm_candidates=warm, warm_level=warm_level))
    return path


def test_a_few_step_checkpoint_round_trips_and_plans_with_its_steps(tmp_path):
    ck = few_step_checkpoint(tmp_path / "ck", steps=3)
    meta = json.loads((ck / "config.json").read_text())
    assert meta["planning"]["sampler"] == "ddim" and meta["planning"]["steps"] == 3
    policy = load_checkpoint(ck)
    assert policy.planning == PlanningConfig(candidates=4, virtual="mean", sampler="ddim",
                                             steps=3, eta=0.0)
    rec = run_episode(SC, 7, [DiffusionPlanner(policy) for _ in range(2)], "d").record
    # one batched U-Net call per DDIM step: 3 where the DDPM chain makes 6
    assert {d["evaluations"]["denoiser"] for d in rec["decisions"]} == {3}
    again = run_episode(SC, 7, [DiffusionPlanner(policy) for _ in range(2)], "d").record
    assert again["final_trace"] == rec["final_trace"]  # reproducible from the seed
    # the same weights with the DDPM chain (a spec override) make other decisions
    ddpm = [DiffusionPlanner(policy, options={"sampler": "ddpm", "steps": "6"})
            for _ in range(2)]
    rec6 = run_episode(SC, 7, ddpm, "d").record
    assert {d["evaluations"]["denoiser"] for d in rec6["decisions"]} == {6}
    assert rec6["final_trace"] != rec["final_trace"]


@pytest.mark.parametrize(("warm", "level"), [(0, 3), (2, 3), (2, 2)])
def test_dppo_fine_tunes_the_ddim_chain(tmp_path, warm, level):
    """The rollout records the DDIM chain's fine-tuned steps (those with k < ft_steps), and
    the trainer's log-probabilities of it equal the worker's; the first minibatch has
    ratio exactly 1. With warm candidates entering at k = 3 (a frozen step) or k = 2 (the
    first fine-tuned one) the same holds: the chain records the warm entry as the input of
    that step, so their fine-tuned transitions are the policy's like any other's."""
    policy = load_checkpoint(few_step_checkpoint(tmp_path / "ck", steps=4, warm=warm,
                                                 warm_level=level))
    policy.ft_denoiser = copy.deepcopy(policy.denoiser)
    cfg = core.DPPOConfig(minibatch=4, epochs=2, critic_warmup=0)
    chain = core.FineTunedChain.of(policy.ddpm, "ddim", 4, cfg.ddim_eta)
    # tiny: K = 6, ft_steps = 3; DDIM(4) runs k = 5, 3, 2, 0, of which 2 and 0 are fine-tuned
    assert chain.ks == (2, 0) and chain.k_prevs == (0, -1)
    p = collect_episode(policy, SC, 5001, cfg)
    assert p["chains"].shape[1:] == (len(chain) + 1, 8, 2)
    b = batch_from_payloads([p])
    with torch.no_grad():
        lp = core.chain_log_prob(policy.ddpm, policy.ft_denoiser, torch.from_numpy(b.chains),
                                 policy.encoder(b.obs(np.arange(len(b)))), cfg, 0.1, chain)
    assert np.abs(lp.numpy() - b.worker_logprobs).max() < 1e-4
    critic = Critic(policy.config)
    learner = core.Learner(policy.ddpm, policy.encoder, policy.ft_denoiser, critic, cfg,
                           0.1, chain=chain)
    st = learner.update(b, 1, np.random.default_rng(0))
    assert st["first_ratio_dev"] == 0 and st["first_approx_kl"] == 0
    assert st["logprob_gap"] < 1e-4 and st["actor_updated"]


def test_dppo_refuses_warm_candidates_entering_inside_the_fine_tuned_steps(tmp_path):
    policy = load_checkpoint(few_step_checkpoint(tmp_path / "ck", steps=4, warm=2,
                                                 warm_level=0))  # after fine-tuned step 2
    with pytest.raises(PlanningError, match="warm_level >= 2, the first fine-tuned step"):
        RolloutPlanner(policy, core.DPPOConfig())


def test_rollout_chain_of_ddpm_checkpoints_is_unchanged(tmp_path):
    """A DDPM checkpoint's fine-tuned chain is still its last ft_steps consecutive steps."""
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    save_checkpoint(tmp_path / "ck", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg)
    policy = load_checkpoint(tmp_path / "ck")
    policy.ft_denoiser = copy.deepcopy(policy.denoiser)
    chain = core.FineTunedChain.of(policy.ddpm, "ddpm", None)
    assert chain.ks == (2, 1, 0) and chain.k_prevs == (1, 0, -1)
    planner = RolloutPlanner(policy, core.DPPOConfig())
    seen = []
    run_episode(SC, 5000, [planner, RolloutPlanner(policy, core.DPPOConfig())],
                on_decision=lambda i, o, p: seen.append(p))
    assert all(p.info["dppo"]["chain"].shape == (4, 8, 2) for p in seen)


def test_warm_candidates_keep_their_guess_at_low_noise_and_forget_it_at_pure_noise():
    """SDEdit: a guess noised to a low level comes back near itself, one noised to the
    chain's first (pure-noise) level is drawn from the data distribution like the rest.
    Data N(0.3, 1): at k = 5 the exact posterior mean of a guess 0.9 is ~0.81, at k = 19
    ~0.30 (alpha_bar 0.85 and 0.006); standard errors ~0.016 at n = 4000."""
    ddpm = DDPM(20, clip_sample=10.0)
    model = GaussianDenoiser(ddpm, m=0.3, s=1.0)
    cond, g = torch.zeros(1, 1), torch.Generator().manual_seed(0)
    guess = torch.full((4000, 1, 2), 0.9)
    for level, near_guess in ((5, True), (19, False)):
        x0 = ddpm.sample(model, cond, 8000, shape=(1, 2), generator=g, sampler="ddim",
                         steps=5, warm=(guess, level)).x0[0]
        fresh, warm = x0[:4000].mean().item(), x0[4000:].mean().item()
        assert abs(fresh - 0.3) < 0.06
        assert (warm > 0.7) if near_guess else abs(warm - 0.3) < 0.06, (level, warm)
    with pytest.raises(ValueError, match="not a step of the chain"):
        ddpm.sample(model, cond, 4, shape=(1, 2), sampler="ddim", steps=5,
                    warm=(guess[:2], 7))
    with pytest.raises(ValueError, match="sampler 'ddim'"):
        ddpm.sample(model, cond, 4, shape=(1, 2), warm=(guess[:2], 5))



@pytest.mark.parametrize("eta", [0.0, 0.5])
def test_warm_rows_are_not_denoised_before_they_enter(eta):
    """Before the warm entry the warm rows would be replaced anyway: without a kept chain the
    sampler denoises only the cold ones. The same samples (the same noise drawn), fewer rows:
    a real U-Net, 2 conditions x 6 candidates, 4 warm entering at the third of 4 steps."""
    torch.manual_seed(1)
    unet = ConditionalUnet1D(2, 16, 8, channels=(8, 16), n_groups=4, step_embed_dim=8).eval()
    rows: list[int] = []

    def model(x, k, cond):
        rows.append(x.shape[0])
        return unet(x, k, cond)

    ddpm = DDPM(20)
    cond, guess = torch.randn(2, 16), 0.3 * torch.randn(4, 8, 2)
    level = ddpm.chain_steps("ddim", 4)[0][2]
    out = {}
    for keep in (True, False):
        rows.clear()
        g = torch.Generator().manual_seed(3)
        out[keep] = ddpm.sample(model, cond, 6, shape=(8, 2), generator=g, sampler="ddim",
                                steps=4, eta=eta, warm=(guess, level), return_chain=keep).x0
        out[keep, "rows"] = list(rows)
    assert torch.equal(out[True], out[False])
    assert out[True, "rows"] == [12, 12, 12, 12]
    assert out[False, "rows"] == [4, 4, 12, 12]  # 2 conditions x 2 cold, then all

def test_warm_start_refines_the_previous_plan_and_is_dropped_on_reset_and_swap(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig.tiny()
    ks = ddim_steps(cfg.denoise_steps, 3)
    save_checkpoint(tmp_path / "ck", encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=4, virtual="mean", sampler="ddim",
                                            steps=3, warm_candidates=2, warm_level=ks[1]))
    policy = load_checkpoint(tmp_path / "ck")
    assert policy.planning.warm_candidates == 2  # round-trips through config.json

    def run(planners):
        warm: dict[int, list[int]] = {}
        rec = run_episode(SC, 7, planners, "d",
                          on_decision=lambda i, o, p: warm.setdefault(i, []).append(
                              p.info["warm"])).record
        return rec, warm

    planners = [DiffusionPlanner(policy) for _ in range(2)]
    rec, warm = run(planners)
    for per_agent in warm.values():  # fresh at an agent's first decision, warm once moving
        assert per_agent[0] == 0 and per_agent[1] == 2
    rec_again, warm_again = run(planners)  # reset drops the last episode's plan
    assert warm_again == warm and rec_again["final_trace"] == rec["final_trace"]
    cold, cold_warm = run([DiffusionPlanner(policy, options={"warm_candidates": "0"})
                           for _ in range(2)])
    assert {w for v in cold_warm.values() for w in v} == {0}
    assert cold["final_trace"] != rec["final_trace"]  # the warm candidates changed choices
    planners[0].swap(policy)
    assert planners[0].carry is None


@pytest.mark.parametrize(("options", "why"), [
    ({"warm_candidates": "5"}, "exceeds candidates=4"),
    ({"warm_candidates": "2", "sampler": "ddpm", "steps": "6"}, "needs sampler 'ddim'"),
    ({"warm_candidates": "2", "warm_level": "4"}, "is not a step of this chain"),
    ({"warm_candidates": "-1"}, "must be an integer >= 0"),
])
def test_invalid_warm_settings_are_refused_with_the_reason(tmp_path, options, why):
    policy = load_checkpoint(few_step_checkpoint(tmp_path / "ck", steps=3))
    with pytest.raises(PlanningError, match=why):
        DiffusionPlanner(policy, options=options)


class RecordingDenoiser(torch.nn.Module):
    """A real tiny U-Net, remembering the inputs of each call."""

    def __init__(self, unet):
        super().__init__()
        self.unet, self.calls = unet, []
        self.horizon, self.action_dim = unet.horizon, unet.action_dim

    def forward(self, x, k, cond):
        self.calls.append((x.clone(), k.clone()))
        return self.unet(x, k, cond)


def one_step_checkpoint(path, warm=2, level=2):
    cfg = PolicyConfig.tiny().replace(prediction="x0")
    save_checkpoint(path, encoder=ObservationEncoder(cfg),
                    denoiser=ConditionalUnet1D.from_config(cfg), config=cfg,
                    planning=PlanningConfig(candidates=4, virtual="mean", sampler="direct",
                                            warm_candidates=warm, warm_level=level))
    return path


def test_direct_sampling_is_one_call_from_each_candidates_own_noise_level():
    cfg = PolicyConfig.tiny().replace(prediction="x0")
    ddpm = DDPM.from_config(cfg)
    model = RecordingDenoiser(ConditionalUnet1D.from_config(cfg).eval())
    cond = torch.randn(1, cfg.cond_dim)
    guess = torch.full((2, 8, 2), 0.5)
    out = ddpm.sample(model, cond, 4, generator=torch.Generator().manual_seed(3),
                      sampler="direct", warm=(guess, 1))
    assert len(model.calls) == 1 and out.ks.tolist() == [5]
    x, k = model.calls[0]
    assert k.tolist() == [5, 5, 1, 1]  # cold at K-1, warm at their level, in one batch
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(4, 8, 2, generator=g)
    warm_noise = torch.randn(1, 2, 8, 2, generator=g).view(2, 8, 2)
    assert torch.equal(x[:2], noise[:2])
    assert torch.allclose(x[2:], ddpm.add_noise(guess, warm_noise, 1))
    # the action is the prediction itself, clamped
    expected = model.unet(x, k, cond.expand(4, -1)).clamp(-1, 1)
    assert torch.allclose(out.x0[0], expected, atol=1e-6)
    with pytest.raises(ValueError, match="no chain"):
        ddpm.sample(model, cond, 4, sampler="direct", return_chain=True)


def test_a_one_step_checkpoint_round_trips_and_plans_with_one_call(tmp_path):
    policy = load_checkpoint(one_step_checkpoint(tmp_path / "ck"))
    assert policy.config.prediction == "x0" and policy.planning.sampler == "direct"
    warmed = []
    rec = run_episode(SC, 7, [DiffusionPlanner(policy) for _ in range(2)], "d",
                      on_decision=lambda i, obs, plan: warmed.append(plan.info["warm"])).record
    assert {d["evaluations"]["denoiser"] for d in rec["decisions"]} == {1}
    assert warmed[:2] == [0, 0] and 2 in warmed  # warm from each agent's second decision
    again = run_episode(SC, 7, [DiffusionPlanner(policy) for _ in range(2)], "d").record
    assert again["final_trace"] == rec["final_trace"]


@pytest.mark.parametrize(("make", "options", "why"), [
    ("eps", {"sampler": "direct"}, "does not fit a denoiser predicting 'eps'"),
    ("x0", {"sampler": "ddim", "steps": "3"}, "does not fit a denoiser predicting 'x0'"),
    ("x0", {"steps": "2"}, "one network call"),
    ("x0", {"warm_level": "6"}, "not a noise level"),
])
def test_a_sampler_that_does_not_fit_the_denoisers_prediction_is_refused(tmp_path, make,
                                                                         options, why):
    ck = (one_step_checkpoint(tmp_path / "ck") if make == "x0"
          else few_step_checkpoint(tmp_path / "ck", steps=3))
    with pytest.raises(PlanningError, match=why):
        DiffusionPlanner(load_checkpoint(ck), options=options)


def test_dppo_refuses_a_one_step_checkpoint_naming_why(tmp_path):
    policy = load_checkpoint(one_step_checkpoint(tmp_path / "ck"))
    with pytest.raises(PlanningError, match="one-step"):
        RolloutPlanner(policy, core.DPPOConfig())


def test_a_planner_swaps_between_a_chain_and_a_one_step_checkpoint(tmp_path):
    """A swap brings the new checkpoint's sampler; an override that does not fit it is
    refused and the old checkpoint kept (a running agent must not end up half-swapped)."""
    chain = load_checkpoint(few_step_checkpoint(tmp_path / "chain", steps=3))
    student = load_checkpoint(one_step_checkpoint(tmp_path / "student"))
    planner = DiffusionPlanner(chain)
    planner.swap(student)
    rec = run_episode(SC, 7, [planner, DiffusionPlanner(student)], "d").record
    assert {d["evaluations"]["denoiser"] for d in rec["decisions"]} == {1}
    pinned = DiffusionPlanner(chain, options={"steps": "3"})
    with pytest.raises(PlanningError, match="one network call"):
        pinned.swap(student)
    assert pinned.policy is chain and pinned.planning.sampler == "ddim"
