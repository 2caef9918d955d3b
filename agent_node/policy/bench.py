"""CPU latency of the policy presets: `python -m agent_node.policy.bench [--threads 1]`.

Per decision: encode one observation (2 frames x 201 nodes, k = 20 neighbours) and run
all denoising steps for 5 candidates. Per training step: a behaviour-cloning step on a
batch of 512 (encoder + U-Net forward, backward, AdamW).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from .config import PolicyConfig
from .ddpm import DDPM
from .encoder import EncoderInput, ObservationEncoder
from .unet import ConditionalUnet1D


def random_obs(cfg: PolicyConfig, batch: int, n: int, k: int, per_sample_graph: bool):
    lead = (batch,) if per_sample_graph else ()
    return EncoderInput(
        node_feats=torch.randn(batch, cfg.frames, n, cfg.node_features),
        pos_enc=torch.randn(*lead, n, cfg.pos_enc_dim),
        agent_feats=torch.randn(batch, cfg.frames, cfg.agent_features),
        neighbors=torch.randint(0, n, (*lead, n, k)),
    )


def timed(fn, repeats: int) -> float:
    """Median wall time; the median, not the mean, because a shared machine adds outliers."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(cfg: PolicyConfig, n_nodes=201, k=20, candidates=5, batch=512, repeats=5,
          train=True):
    enc, unet = ObservationEncoder(cfg), ConditionalUnet1D.from_config(cfg)
    ddpm = DDPM.from_config(cfg)
    obs = random_obs(cfg, 1, n_nodes, k, per_sample_graph=False)
    with torch.inference_mode():
        t_enc = timed(lambda: enc(obs), repeats)
        cond = enc(obs)
        t_den = timed(lambda: ddpm.sample(unet, cond, candidates), repeats)

    params = list(enc.parameters()) + list(unet.parameters())
    n_par = sum(p.numel() for p in params)
    if not train:
        return {"params": n_par, "encoder_s": t_enc, "denoise_s": t_den,
                "decision_s": t_enc + t_den, "train_step_s": float("nan")}
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=1e-6)
    big = random_obs(cfg, batch, n_nodes, k, per_sample_graph=True)
    x0 = torch.randn(batch, cfg.horizon, cfg.action_dim).clamp(-1, 1)

    def train_step():
        loss = ddpm.training_loss(unet, x0, enc(big))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t_train = timed(train_step, max(1, repeats // 2))
    return {"params": n_par, "encoder_s": t_enc, "denoise_s": t_den,
            "decision_s": t_enc + t_den, "train_step_s": t_train}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--no-train", action="store_true", help="inference latency only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    for name in ("reference", "cpu"):
        cfg = getattr(PolicyConfig, name)()
        r = bench(cfg, batch=args.batch, repeats=args.repeats, train=not args.no_train)
        print(f"{name:9s} params {r['params']:>9,d}  encoder {1e3 * r['encoder_s']:7.1f} ms  "
              f"{cfg.denoise_steps} steps x5 {1e3 * r['denoise_s']:7.1f} ms  "
              f"decision {1e3 * r['decision_s']:7.1f} ms  "
              f"train step (batch {args.batch}) {r['train_step_s']:6.2f} s  "
              f"[threads={args.threads}, attention={cfg.attention}]")


if __name__ == "__main__":
    main()
