"""Policy package: shapes, diffusion maths, a tiny training run, and checkpoint safety."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from agent_node.policy import (
    DDPM,
    CheckpointError,
    ConditionalUnet1D,
    Critic,
    EncoderInput,
    ObservationEncoder,
    PolicyConfig,
    load_checkpoint,
    log_prob,
    neighbor_mask,
    save_checkpoint,
)

N_NODES, K_NN = 12, 3


@pytest.fixture(autouse=True)
def _seed_and_one_thread():
    # Tiny tensors: extra threads only contend with each other on a 2-core machine.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def make_obs(cfg: PolicyConfig, batch: int = 3, n: int = N_NODES, seed: int = 0) -> EncoderInput:
    g = torch.Generator().manual_seed(seed)
    # each node's k "nearest" neighbours: the next k indices around a ring
    nb = (torch.arange(n)[:, None] + torch.arange(1, K_NN + 1)[None, :]) % n
    return EncoderInput(
        node_feats=torch.randn(batch, cfg.frames, n, cfg.node_features, generator=g),
        pos_enc=torch.randn(n, cfg.pos_enc_dim, generator=g),
        agent_feats=torch.randn(batch, cfg.frames, cfg.agent_features, generator=g),
        neighbors=nb,
    )


# ---------------------------------------------------------------------------- config


def test_config_roundtrip_and_presets():
    for cfg in (PolicyConfig.reference(), PolicyConfig.cpu(), PolicyConfig.tiny()):
        assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    ref = PolicyConfig.reference()
    assert (ref.embed_dim, ref.n_heads, ref.n_layers, ref.ff_dim) == (64, 8, 3, 512)
    assert ref.unet_channels == (64, 128) and ref.cond_dim == 128
    assert (ref.denoise_steps, ref.ft_steps, ref.attention) == (20, 10, "full")
    with pytest.raises(ValueError, match="unknown keys"):
        PolicyConfig.from_dict({**ref.to_dict(), "embed_dimm": 3})
    with pytest.raises(ValueError, match="horizon"):
        PolicyConfig(horizon=6, unet_channels=(8, 16, 32))


# ---------------------------------------------------------------------------- U-Net


@pytest.mark.parametrize("horizon", [8, 16])
def test_unet_output_shape(horizon):
    net = ConditionalUnet1D(2, cond_dim=6, horizon=horizon, channels=(8, 16), n_groups=4,
                            step_embed_dim=8)
    x = torch.randn(4, horizon, 2)
    assert net(x, torch.tensor([0, 1, 2, 3]), torch.randn(4, 6)).shape == (4, horizon, 2)
    assert net(x, 5, torch.randn(4, 6)).shape == (4, horizon, 2)  # int step broadcasts


def test_unet_rejects_bad_horizon_and_input():
    with pytest.raises(ValueError, match="divisible"):
        ConditionalUnet1D(2, cond_dim=6, horizon=6, channels=(8, 16, 32), n_groups=4)
    net = ConditionalUnet1D(2, cond_dim=6, horizon=8, channels=(8, 16), n_groups=4,
                            step_embed_dim=8)
    with pytest.raises(ValueError, match="shape"):
        net(torch.randn(4, 16, 2), 0, torch.randn(4, 6))
    with pytest.raises(ValueError, match="cond"):
        net(torch.randn(4, 8, 2), 0, torch.randn(4, 5))


# ---------------------------------------------------------------------------- encoder


def test_neighbor_mask_includes_self_and_skips_padding():
    nb = torch.tensor([[1, -1], [0, 2], [-1, -1]])
    m = neighbor_mask(nb, 3)
    expect = torch.tensor([[1, 1, 0], [1, 1, 1], [0, 0, 1]], dtype=torch.bool)
    assert torch.equal(m, expect)
    assert neighbor_mask(nb.expand(4, 3, 2), 3).shape == (4, 3, 3)


def test_encoder_shapes_full_and_neighbors():
    tiny = PolicyConfig.tiny()
    for attention in ("full", "neighbors"):
        cfg = tiny.replace(attention=attention)
        cond = ObservationEncoder(cfg)(make_obs(cfg))
        assert cond.shape == (3, cfg.frames * cfg.embed_dim)
    # batched pos_enc / neighbors give the same result as shared ones
    cfg = tiny
    enc, obs = ObservationEncoder(cfg), make_obs(cfg)
    batched = EncoderInput(obs.node_feats, obs.pos_enc.expand(3, -1, -1), obs.agent_feats,
                           obs.neighbors.expand(3, -1, -1))
    torch.testing.assert_close(enc(obs), enc(batched))
    # a dict is accepted too
    torch.testing.assert_close(enc(vars(obs)), enc(obs))


def test_neighbor_masking_changes_output():
    cfg_nb = PolicyConfig.tiny()
    enc_nb = ObservationEncoder(cfg_nb)
    enc_full = ObservationEncoder(cfg_nb.replace(attention="full"))
    enc_full.load_state_dict(enc_nb.state_dict())  # identical weights
    obs = make_obs(cfg_nb)
    assert not torch.allclose(enc_nb(obs), enc_full(obs), atol=1e-4)
    # every node a neighbour of every node == full attention
    everyone = EncoderInput(obs.node_feats, obs.pos_enc, obs.agent_feats,
                            torch.arange(N_NODES).expand(N_NODES, -1))
    torch.testing.assert_close(enc_nb(everyone), enc_full(obs))


def test_frames_share_the_encoder():
    cfg = PolicyConfig.tiny()
    enc, obs = ObservationEncoder(cfg), make_obs(cfg)
    swapped = EncoderInput(obs.node_feats.flip(1), obs.pos_enc, obs.agent_feats.flip(1),
                           obs.neighbors)
    d = cfg.embed_dim
    a, b = enc(obs), enc(swapped)
    torch.testing.assert_close(a[:, :d], b[:, d:])
    torch.testing.assert_close(a[:, d:], b[:, :d])


def test_encoder_rejects_bad_input():
    cfg = PolicyConfig.tiny()
    enc, obs = ObservationEncoder(cfg), make_obs(cfg)
    with pytest.raises(ValueError, match="neighbors"):
        enc(EncoderInput(obs.node_feats, obs.pos_enc, obs.agent_feats, None))
    with pytest.raises(ValueError, match="node_feats"):
        enc(EncoderInput(obs.node_feats[:, :1], obs.pos_enc, obs.agent_feats, obs.neighbors))


# ---------------------------------------------------------------------------- DDPM


def test_schedule():
    d = DDPM(20)
    assert torch.all(d.betas[1:] >= d.betas[:-1])
    assert torch.all(d.alphas_cumprod[1:] < d.alphas_cumprod[:-1])
    assert torch.all((d.alphas_cumprod > 0) & (d.alphas_cumprod < 1))
    assert d.betas.max() <= 0.999 + 1e-6
    x0, noise = torch.randn(64, 8, 2), torch.randn(64, 8, 2)
    near = d.add_noise(x0, noise, 0)
    assert (near - x0).abs().mean() < 0.1 * noise.abs().mean() + 0.02
    far = d.add_noise(x0, noise, 19)
    torch.testing.assert_close(far, noise, atol=0.05, rtol=0)  # sqrt(abar) ~ 0.0025


class OracleEps(torch.nn.Module):
    """Predicts the exact noise for a known x0: the reverse process must return x0."""

    horizon, action_dim = 8, 2

    def __init__(self, ddpm: DDPM, x0: torch.Tensor):
        super().__init__()
        self.ddpm, self.x0 = ddpm, x0

    def forward(self, x, k, cond):
        a = self.ddpm.alphas_cumprod[k].view(-1, 1, 1)
        return (x - a.sqrt() * self.x0) / (1 - a).sqrt()


def test_reverse_process_recovers_x0_with_oracle():
    d = DDPM(20)
    x0 = torch.rand(1, 8, 2) * 1.6 - 0.8
    out = d.sample(OracleEps(d, x0), torch.zeros(1, 3), 1, deterministic=True)
    torch.testing.assert_close(out.x0[:, 0], x0, atol=1e-4, rtol=0)
    # stochastic DDPM too: the final step is the clamped x0 prediction
    g = torch.Generator().manual_seed(1)
    out = d.sample(OracleEps(d, x0), torch.zeros(1, 3), 1, generator=g)
    torch.testing.assert_close(out.x0[:, 0], x0, atol=1e-4, rtol=0)


def tiny_unet(cond_dim: int = 4) -> ConditionalUnet1D:
    return ConditionalUnet1D(2, cond_dim=cond_dim, horizon=8, channels=(8, 16), n_groups=4,
                             step_embed_dim=8)


def test_sample_shapes_clamp_and_seed():
    d, net = DDPM(6, clip_sample=1.0, ft_steps=3), tiny_unet()
    cond = torch.randn(2, 4)
    with torch.no_grad():  # make the predictions large so the clamp has work to do
        net.final[-1].bias.fill_(-30.0)
    out = d.sample(net, cond, 5, return_chain=True, min_std=0.5,
                   generator=torch.Generator().manual_seed(3))
    assert out.x0.shape == (2, 5, 8, 2)
    assert out.chain.shape == (2, 5, 7, 8, 2)
    assert out.means.shape == out.stds.shape == (2, 5, 6, 8, 2)
    assert out.ks.tolist() == [5, 4, 3, 2, 1, 0]
    assert out.x0.abs().max() <= 1.0
    torch.testing.assert_close(out.chain[:, :, -1], out.x0)
    assert out.stds.min() >= 0.5
    again = d.sample(net, cond, 5, min_std=0.5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again.x0, out.x0)


def test_ft_model_runs_the_last_steps():
    calls = []

    class Recorder(torch.nn.Module):
        horizon, action_dim = 8, 2

        def __init__(self, name):
            super().__init__()
            self.name = name

        def forward(self, x, k, cond):
            calls.append((self.name, int(k[0])))
            return torch.zeros_like(x)

    d = DDPM(6, ft_steps=2)
    d.sample(Recorder("frozen"), torch.zeros(1, 3), 2, ft_model=Recorder("ft"))
    assert calls == [("frozen", 5), ("frozen", 4), ("frozen", 3), ("frozen", 2),
                     ("ft", 1), ("ft", 0)]


def test_log_prob_and_step_floor():
    mean, std = torch.zeros(100), torch.full((100,), 0.3)
    x = torch.linspace(-2, 2, 100)
    lp = log_prob(x, mean, std)
    assert lp.min() >= -5 and lp.max() <= 2
    assert log_prob(mean, mean, std).max() >= lp.max()
    exact = torch.distributions.Normal(mean, std).log_prob(x)
    torch.testing.assert_close(log_prob(x, mean, std, clamp=None), exact)
    assert log_prob(mean[:1], mean[:1], torch.full((1,), 1e-3)).item() == 2.0  # clamped from above

    d, net = DDPM(6, ft_steps=3), tiny_unet()
    xk, cond = torch.randn(3, 8, 2), torch.randn(3, 4)
    m, s = d.step_mean_std(net, xk, torch.tensor([0, 2, 5]), cond, min_std=0.2)
    assert m.shape == s.shape == xk.shape and s.min() >= 0.2
    # the chain's means are what step_mean_std recomputes (DPPO's ratio starts at 1)
    out = d.sample(net, cond, 1, return_chain=True, min_std=0.2)
    i = 4
    k = int(out.ks[i])
    m2, s2 = d.step_mean_std(net, out.chain[:, 0, i], k, cond, min_std=0.2)
    torch.testing.assert_close(m2, out.means[:, 0, i])
    torch.testing.assert_close(s2, out.stds[:, 0, i])
    ks, x_in, x_out = out.last(2)
    assert ks.tolist() == [1, 0] and x_in.shape == x_out.shape == (3, 1, 2, 8, 2)
    torch.testing.assert_close(x_out[:, :, -1], out.x0)
    torch.testing.assert_close(x_in[:, :, 1], x_out[:, :, 0])


def test_tiny_model_learns_toy_targets():
    """condition (one-hot of 2) -> a fixed sequence each; the BC loss must fall."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    d, net = DDPM(20), tiny_unet(cond_dim=2)
    ramp = torch.linspace(-0.8, 0.8, 8)
    targets = torch.stack([torch.stack([ramp, ramp.flip(0)], -1),
                           torch.stack([-ramp, 0.5 * ramp], -1)])  # (2, 8, 2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(200):
        label = torch.randint(0, 2, (32,), generator=g)
        loss = d.training_loss(net, targets[label], torch.eye(2)[label], n_noise=2, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < first / 4, (first, last)  # seed 0: ~0.98 -> ~0.07


# ---------------------------------------------------------------------------- checkpoints


def build(cfg: PolicyConfig, with_ft: bool = True):
    enc, den = ObservationEncoder(cfg), ConditionalUnet1D.from_config(cfg)
    ft = ConditionalUnet1D.from_config(cfg) if with_ft else None
    return enc, den, ft


def test_checkpoint_roundtrip(tmp_path: Path):
    cfg = PolicyConfig.tiny()
    enc, den, ft = build(cfg)
    critic = Critic(cfg)
    version = save_checkpoint(tmp_path / "ck", encoder=enc, denoiser=den, config=cfg,
                              ft_denoiser=ft, critic=critic, training={"epochs": 1},
                              evaluation={"val_trace": 12.5})
    loaded = load_checkpoint(tmp_path / "ck")
    meta = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert version == loaded.version == meta["weights_sha256"][:12]
    assert loaded.config == cfg and meta["has_ft_denoiser"] and meta["ft_steps"] == cfg.ft_steps
    assert loaded.meta["evaluation"] == {"val_trace": 12.5}

    obs = make_obs(cfg)
    x, k = torch.randn(3, 8, 2), torch.tensor([0, 1, 2])
    with torch.no_grad():
        cond = enc(obs)
        torch.testing.assert_close(loaded.encoder(obs), cond, rtol=0, atol=0)
        torch.testing.assert_close(loaded.denoiser(x, k, cond), den(x, k, cond), rtol=0, atol=0)
        torch.testing.assert_close(loaded.ft_denoiser(x, k, cond), ft(x, k, cond), rtol=0, atol=0)
        torch.testing.assert_close(loaded.critic(obs), critic(obs), rtol=0, atol=0)
    deltas = loaded.sample_deltas(obs, 5, generator=torch.Generator().manual_seed(0))
    assert deltas.shape == (3, 5, 8, 2)
    assert deltas.abs().max() <= cfg.action_scale * cfg.clip_sample + 1e-6
    # evaluation must run the fine-tuned steps, not only the frozen copy
    frozen_only = loaded.ddpm.sample(loaded.denoiser, cond, 5,
                                     generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(deltas, frozen_only.x0 * cfg.action_scale)

    # a behaviour-cloned checkpoint has no ft_denoiser
    enc, den, _ = build(cfg, with_ft=False)
    save_checkpoint(tmp_path / "bc", encoder=enc, denoiser=den, config=cfg)
    assert load_checkpoint(tmp_path / "bc").ft_denoiser is None


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    cfg = PolicyConfig.tiny()
    enc, den, ft = build(cfg)
    save_checkpoint(tmp_path / "ck", encoder=enc, denoiser=den, config=cfg, ft_denoiser=ft)
    return tmp_path / "ck"


def test_tampered_weights_refused(saved: Path):
    w = saved / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-5] ^= 0x01  # one bit of one weight
    w.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(saved)


def test_config_mismatch_names_the_tensor(saved: Path):
    meta = json.loads((saved / "config.json").read_text())
    meta["policy"]["unet_channels"] = [8, 20]
    meta["policy"]["n_groups"] = 4
    (saved / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"tensor denoiser\.\S+ has shape") as e:
        load_checkpoint(saved)
    assert "expects" in str(e.value)


def test_unexpected_tensors_refused(saved: Path):
    meta = json.loads((saved / "config.json").read_text())
    meta["has_ft_denoiser"] = False  # the ft_denoiser tensors are still in the file
    (saved / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="ft_denoiser"):
        load_checkpoint(saved)


def test_missing_and_malformed_refused(saved: Path, tmp_path: Path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")
    cfg_text = (saved / "config.json").read_text()
    (saved / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="JSON"):
        load_checkpoint(saved)
    meta = json.loads(cfg_text)
    meta["schema_version"] = 99
    (saved / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="schema_version"):
        load_checkpoint(saved)
    (saved / "config.json").write_text(cfg_text)
    load_checkpoint(saved)  # restored: loads again
    (saved / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors"):
        load_checkpoint(saved)


def test_policy_package_is_transport_free():
    src = Path(__file__).resolve().parents[1] / "agent_node" / "policy"
    for f in src.glob("*.py"):
        assert "zenoh" not in f.read_text(), f


def test_oversize_files_and_huge_configs_refused_before_building_or_hashing(saved: Path):
    import time

    from agent_node.policy import checkpoint as ck

    meta = json.loads((saved / "config.json").read_text())
    huge = dict(meta, policy={**meta["policy"], "ff_dim": 10**9})  # once: 16 s, 2 GB
    (saved / "config.json").write_text(json.dumps(huge))
    with pytest.raises(CheckpointError, match="ff_dim .* over its limit"):
        load_checkpoint(saved)
    big = dict(meta, policy={**meta["policy"], "embed_dim": 2048, "n_heads": 8,
                             "ff_dim": 16384, "n_layers": 32})  # each size within its limit
    (saved / "config.json").write_text(json.dumps(big))
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match="parameters, over the cap"):
        load_checkpoint(saved)
    assert time.perf_counter() - t0 < 10.0  # built on the meta device: nothing allocated
    (saved / "config.json").write_text(json.dumps(meta))
    with open(saved / "config.json", "r+b") as f:  # 100 MB of config (sparse: no disk)
        f.truncate(100 << 20)
    with pytest.raises(CheckpointError, match="over the cap"):
        load_checkpoint(saved)
    (saved / "config.json").write_text(json.dumps(meta))
    with open(saved / "model.safetensors", "r+b") as f:  # 4 GiB of weights, sparse
        f.truncate(4 << 30)
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match="over the cap"):
        load_checkpoint(saved)
    assert time.perf_counter() - t0 < 1.0  # never hashed
    assert ck.MAX_WEIGHTS_BYTES < 4 << 30
