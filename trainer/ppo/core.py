"""PPO for IntentMAIPP's pointer policy: the batch, the loss (CleanRL's), one update.
Pure torch/numpy; the bus lives in trainer/ppo/run.py, the episodes in trainer/ppo/rollout.py.

The action of a decision (PPOConfig.action): "sampled", the default, is on-policy: the
agent walks the first hop of a path drawn from the pointer, and that hop is the action
(the other sampled paths still make its intent). "best" walks the planner's best of the 8
sampled paths by predicted trace and takes that whole path as the action, its
log-probability summed over its hops (choosing the best treated as part of the
environment, as DPPO does); our first run used it and the policy got worse (BENCHMARKS.md,
IntentMAIPP section), which an action not drawn from the policy allows. The LSTM state
before the decision is stored with it and fed back as part of the observation (truncated
backpropagation of one decision), so the trainer recomputes exactly what the worker did.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agent_node.policy.pointer import PointerNet, RoadmapTables, walk
from trainer.dppo.core import explained_variance, gae


@dataclass
class PPOConfig:
    lr: float = 5e-5
    lr_decay: float = 0.96  # lr x lr_decay every decay_every optimizer updates
    decay_every: int = 32
    clip: float = 0.2
    gamma: float = 0.999
    gae_lambda: float = 0.95
    minibatch: int = 512  # decisions
    epochs: int = 8
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float | None = None  # the reference names none
    target_kl: float | None = None  # CleanRL's early stop (None: never)
    reward: str = "terminal"  # "terminal" (r_f, the reference) | "shaped" (trainer/dppo/rollout.py)
    # "sampled": on-policy, the walked hop is drawn from the pointer and is the action (the
    # 8 sampled paths still make the intent); "best": the planner's best-of-8 path by
    # predicted trace is the action (DPPO's view: the choice is part of the environment).
    action: str = "sampled"

    def __post_init__(self) -> None:
        if self.reward not in ("terminal", "shaped"):
            raise ValueError(f"reward must be 'terminal' or 'shaped', got {self.reward!r}")
        if self.action not in ("sampled", "best"):
            raise ValueError(f"action must be 'sampled' or 'best', got {self.action!r}")
        if not 0 < self.clip < 1:
            raise ValueError(f"clip must be in (0, 1), got {self.clip}")
        if self.lr < 0 or not 0 < self.lr_decay <= 1 or self.decay_every < 1:
            raise ValueError(f"need lr >= 0, 0 < lr_decay <= 1, decay_every >= 1; got "
                             f"{self.lr}, {self.lr_decay}, {self.decay_every}")
        if self.minibatch < 1 or self.epochs < 1:
            raise ValueError(f"minibatch and epochs must be >= 1, got {self.minibatch}, "
                             f"{self.epochs}")
        if self.target_kl is not None and self.target_kl <= 0:
            raise ValueError(f"target_kl must be > 0, got {self.target_kl}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PPOConfig:
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in fields(cls)}})


@dataclass
class Batch:
    """One iteration's decisions, each agent's trajectory contiguous and ending in done.
    Per decision: node_feats (B,N,5), current node (B,), remaining budget (B,), LSTM state
    h, c (B,d) before it, the chosen path (B,hops) -1 padded, the worker's log-prob (B,),
    reward, done, episode (B,) indexing pos_enc (E,N,32) and the roadmap tables."""

    node_feats: np.ndarray
    current: np.ndarray
    remaining: np.ndarray
    h: np.ndarray
    c: np.ndarray
    paths: np.ndarray
    logprobs: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    episode: np.ndarray
    pos_enc: np.ndarray
    tables: list[RoadmapTables]

    def __len__(self) -> int:
        return len(self.rewards)


class Learner:
    """The network, its optimizer and lr schedule; `update` is one PPO iteration."""

    def __init__(self, net: PointerNet, cfg: PPOConfig, mu_th: float, chunk: int = 256):
        self.net, self.cfg, self.mu_th, self.chunk = net, cfg, mu_th, chunk
        self.opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        self.updates = 0  # optimizer steps so far: the lr schedule's clock
        net.eval()  # no dropout or batch norm: eval keeps it explicit

    def lr(self) -> float:
        c = self.cfg
        return c.lr * c.lr_decay ** (self.updates // c.decay_every)

    def state_dict(self) -> dict[str, Any]:
        return {"opt": self.opt.state_dict(), "updates": self.updates}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.opt.load_state_dict(sd["opt"])
        self.updates = int(sd["updates"])

    @staticmethod
    def tensors(batch: Batch) -> dict[str, Tensor]:
        return {"node_feats": torch.from_numpy(batch.node_feats),
                "current": torch.from_numpy(batch.current.astype(np.int64)),
                "remaining": torch.from_numpy(batch.remaining.astype(np.float32)),
                "h": torch.from_numpy(batch.h), "c": torch.from_numpy(batch.c),
                "paths": torch.from_numpy(batch.paths.astype(np.int64)),
                "episode": torch.from_numpy(batch.episode.astype(np.int64)),
                "pos_enc": torch.from_numpy(batch.pos_enc),
                "dist": torch.from_numpy(np.stack([t.dist for t in batch.tables])),
                "neighbors": torch.from_numpy(np.stack([t.neighbors for t in batch.tables]))}

    def update(self, batch: Batch, iteration: int, rng: np.random.Generator
               ) -> dict[str, float]:
        """One PPO iteration over `batch` (`iteration` as the DPPO trainer passes it: PPO
        has no critic warm-up, so every iteration updates the whole network)."""
        cfg, n = self.cfg, len(batch)
        T = self.tensors(batch)
        # the per-episode tables are indexed, not sliced: keep them whole in `evaluate`
        per_decision = {k: v for k, v in T.items() if k not in ("pos_enc", "dist", "neighbors")}
        shared = {k: T[k] for k in ("pos_enc", "dist", "neighbors")}

        def ev(idx):
            return self.evaluate(idx, per_decision, shared)

        n_mb = max(1, math.ceil(n / cfg.minibatch))
        first = np.array_split(rng.permutation(n), n_mb)
        # Old log-probs and values in exactly the first epoch's minibatches: its first
        # minibatch then repeats this forward pass bit for bit (ratio exactly 1).
        old_lp, values = torch.empty(n), torch.empty(n)
        with torch.no_grad():
            for mb in first:
                lp, v, _ = ev(mb)
                old_lp[mb], values[mb] = lp, v
        values_np = values.numpy().astype(np.float64)
        adv, ret = gae(batch.rewards.astype(np.float64), values_np, batch.dones, cfg.gamma,
                       cfg.gae_lambda)
        adv_t, ret_t = torch.from_numpy(adv).float(), torch.from_numpy(ret).float()
        gap = float((old_lp - torch.from_numpy(batch.logprobs)).abs().max())

        log: dict[str, list] = {k: [] for k in ("pg_loss", "v_loss", "approx_kl", "clipfrac",
                                                "entropy")}
        ratios, v_first = [], []
        first_dev = first_kl = float("nan")
        kl_stop = False
        for epoch in range(cfg.epochs):
            order = first if epoch == 0 else np.array_split(rng.permutation(n), n_mb)
            for j, mb in enumerate(order):
                new_lp, v, ent = ev(mb)
                logratio = new_lp - old_lp[mb]
                ratio = logratio.exp()
                a = adv_t[mb]
                a = (a - a.mean()) / (a.std() + 1e-8) if len(mb) > 1 else a * 0
                pg_loss = torch.max(-a * ratio,
                                    -a * torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip)).mean()
                v_loss = 0.5 * ((v - ret_t[mb]) ** 2).mean()
                entropy = ent.mean()
                loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
                with torch.no_grad():  # k3 estimator (Schulman), as CleanRL logs it
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfrac = ((ratio - 1).abs() > cfg.clip).float().mean()
                if cfg.target_kl is not None and approx_kl > cfg.target_kl:
                    kl_stop = True
                    break
                for group in self.opt.param_groups:
                    group["lr"] = self.lr()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.max_grad_norm)
                self.opt.step()
                self.updates += 1
                if epoch == 0 and j == 0:
                    first_dev = float((ratio.detach() - 1).abs().max())
                    first_kl = float(approx_kl)
                if epoch == 0:
                    v_first.append(v_loss.item())
                log["pg_loss"].append(pg_loss.item())
                log["v_loss"].append(v_loss.item())
                log["approx_kl"].append(float(approx_kl))
                log["clipfrac"].append(float(clipfrac))
                log["entropy"].append(float(entropy.detach()))
                ratios.append(ratio.detach())
            if kl_stop:
                break
        r = torch.cat(ratios) if ratios else torch.ones(1)
        mean = lambda k: float(np.mean(log[k])) if log[k] else float("nan")  # noqa: E731
        return {"decisions": n, "minibatches": len(log["pg_loss"]), "kl_stop": kl_stop,
                "pg_loss": mean("pg_loss"), "entropy": mean("entropy"),
                "v_loss_first_epoch": float(np.mean(v_first)) if v_first else float("nan"),
                "v_loss_last_epoch": float(np.mean(log["v_loss"][-n_mb:])) if log["v_loss"]
                else float("nan"),
                "approx_kl": mean("approx_kl"), "clipfrac": mean("clipfrac"),
                "ratio_mean": float(r.mean()), "ratio_min": float(r.min()),
                "ratio_max": float(r.max()), "first_ratio_dev": first_dev,
                "first_approx_kl": first_kl,
                "explained_variance": explained_variance(values_np, ret),
                "value_mean": float(values_np.mean()), "return_mean": float(ret.mean()),
                "logprob_gap": gap, "lr": self.lr(), "actor_updated": True}

    def evaluate(self, idx: np.ndarray, per_decision: dict, shared: dict):
        """Log-probs of the recorded paths, values and entropies of decisions idx."""
        i = torch.from_numpy(np.asarray(idx, dtype=np.int64))
        t = {k: v[i] for k, v in per_decision.items()}
        ep = t["episode"]
        H, g = self.net.encode(t["node_feats"], shared["pos_enc"][ep])
        w = walk(self.net, H, g, shared["dist"], shared["neighbors"], ep, t["current"],
                 t["remaining"], self.mu_th, (t["h"], t["c"]), paths=t["paths"])
        return w.logp, w.value, w.entropy
