"""Reward fine-tuning: the one-call proposer trained through the score itself.

`aid`'s U-Net maps noise to a whole path in one call, and the score every planner ranks
paths by (the covariance trace predicted over the interest area after measuring along
the path, docs/SCORING.md) is a smooth function of the path's waypoints. So instead of
cloning a search's choices, the proposer can descend the score: for a batch of recorded
decisions (the belief's measurement points, the peers' planned points, the grid mean and
the frames the encoder reads), the U-Net's proposals are walked at the measurement
spacing as the planner walks them, scored in torch as `predicted_traces` scores them
(virtual values "mean", double precision), and the loss is their traces relative to the
trace before them: their mean, and their soft minimum, which pulls on the best few (the
planner keeps the best of its candidates). This is reward backpropagation into a one-step
generator (as DRaFT and AlignProp fine-tune diffusion models on a differentiable reward),
with the GP score as the reward; each proposal descends from where its noise put it.

The score's gradient skips the interest test (a step function, zero almost everywhere);
its value is exact. `collect_states` records decisions from episodes of any learned
planner (the engine, in process); the encoder is trained from the recorded frames, or
kept frozen and its recorded condition used.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from agent_node.policy.checkpoint import load_checkpoint, save_checkpoint
from belief_service.core import atomic

SQRT3 = math.sqrt(3.0)
PAD_NOISE = 1e12  # a waypoint past the budget: no information (as the numpy score)


# ---------------------------------------------------------------- the score, in torch
def matern32_t(a: torch.Tensor, b: torch.Tensor, length_scale: float,
               prior_var: float) -> torch.Tensor:
    """Matern 3/2 between (..., n, 2) and (..., m, 2); differentiable at coincident points
    (the kernel's slope is 0 there)."""
    d2 = ((a[..., :, None, :] - b[..., None, :, :]) ** 2).sum(-1)
    r = SQRT3 * torch.sqrt(d2 + 1e-24) / length_scale
    return prior_var * (1.0 + r) * torch.exp(-r)


@dataclass
class ScoreState:
    """What one decision's score needs from its belief and its peers, conditioned once
    (no gradient): the factor of the measured and the peers' points, and the grid points
    of interest after both, with their rows."""

    points: torch.Tensor  # (n, 2): the belief's measurements, then the peers' plans
    L: torch.Tensor  # (n, n) Cholesky factor of K + noise
    grid: torch.Tensor  # (G', 2) grid points of interest after the peers
    Vg: torch.Tensor  # (n, G') L^-1 K(points, grid)
    mean: torch.Tensor  # (G',)
    var: torch.Tensor  # (G',)
    length_scale: float
    prior_var: float
    noise_var: float
    mu_th: float
    beta: float

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.points, self.L, self.grid,
                                                           self.Vg, self.mean, self.var))

    @property
    def trace(self) -> float:
        """The trace before any candidate: what a candidate's score is relative to."""
        return float(self.var.sum())


def score_state(measured: np.ndarray, peers: np.ndarray, grid: np.ndarray,
                grid_mean: np.ndarray, length_scale: float, prior_var: float,
                noise_var: float, mu_th: float, beta: float) -> ScoreState:
    """The belief's measurement points and the peers' planned points, with the belief's
    grid mean (values "mean": the peers move the variance only)."""
    pts = torch.from_numpy(np.vstack([measured.reshape(-1, 2), peers.reshape(-1, 2)]))
    g = torch.from_numpy(np.asarray(grid, dtype=float))
    mean = torch.from_numpy(np.asarray(grid_mean, dtype=float))
    if len(pts):
        K = matern32_t(pts, pts, length_scale, prior_var)
        L = torch.linalg.cholesky(K + noise_var * torch.eye(len(pts), dtype=K.dtype))
        V = torch.linalg.solve_triangular(L, matern32_t(pts, g, length_scale, prior_var),
                                          upper=False)
        var = prior_var - (V * V).sum(0)
    else:
        L = torch.zeros((0, 0), dtype=torch.float64)
        V = torch.zeros((0, len(g)), dtype=torch.float64)
        var = torch.full((len(g),), prior_var, dtype=torch.float64)
    keep = mean + beta * torch.sqrt(var.clamp_min(0.0)) >= mu_th
    return ScoreState(pts, L, g[keep], V[:, keep], mean[keep], var[keep], length_scale,
                      prior_var, noise_var, mu_th, beta)


def traces_t(st: ScoreState, paths: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(C, m, 2) paths, (C, m) bool mask of the waypoints within the budget -> (C,) traces,
    the same function as `predicted_traces(with_virtual(belief, peers, "mean"), ...)`."""
    C, m, _ = paths.shape
    if len(st.grid) == 0:
        return paths.sum((1, 2)) * 0.0
    ls, pv = st.length_scale, st.prior_var
    U = paths.reshape(-1, 2)
    kug = matern32_t(U, st.grid, ls, pv)  # (Cm, G')
    S = matern32_t(paths, paths, ls, pv)  # (C, m, m)
    if len(st.points):
        A = torch.linalg.solve_triangular(st.L, matern32_t(st.points, U, ls, pv), upper=False)
        kug = kug - A.T @ st.Vg
        Ac = A.T.reshape(C, m, -1)
        S = S - Ac @ Ac.transpose(1, 2)
    noise = torch.where(mask, st.noise_var, PAD_NOISE).to(S.dtype)
    S = S + torch.diag_embed(noise)
    Lc = torch.linalg.cholesky(S)
    B = torch.linalg.solve_triangular(Lc, kug.reshape(C, m, -1), upper=False)
    var = (st.var[None] - (B * B).sum(1)).clamp_min(0.0)
    with torch.no_grad():
        interest = st.mean[None] + st.beta * torch.sqrt(var) >= st.mu_th
    return (var * interest).sum(1)


def reflect_t(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    low, high = p < 0.0, p > 1.0
    p = torch.where(low, -p, torch.where(high, 2.0 - p, p))
    return p.clamp(0.0, 1.0), low | high


def walk_t(start: torch.Tensor, deltas: torch.Tensor, step: float) -> torch.Tensor:
    """`shoot.heading_walk` of the deltas' headings: (C, T, 2) deltas from start (2,) ->
    (C, T, 2) waypoints one `step` apart, mirrored at the map's edges."""
    unit = deltas / torch.sqrt((deltas * deltas).sum(-1, keepdim=True) + 1e-24)
    pos = start.expand(len(deltas), 2)
    flip = torch.ones_like(pos)
    out = []
    for t in range(deltas.shape[1]):
        pos, mirrored = reflect_t(pos + step * flip * unit[:, t])
        flip = torch.where(mirrored, -flip, flip)
        out.append(pos)
    return torch.stack(out, 1)


def within_budget(start: torch.Tensor, way: torch.Tensor, budget: float) -> torch.Tensor:
    """The planner's own `cut_to_budget` mask of torch waypoints (no gradient)."""
    from agent_node.core.planner import cut_to_budget

    return torch.from_numpy(cut_to_budget(start.detach().numpy(), way.detach().numpy(), budget))


# ------------------------------------------------------------------ recorded decisions
PER_STATE = ("cond", "position", "remaining", "guess", "has_guess", "grid_mean", "seed",
             "agents", "episode", "node", "agent", "node_before", "agent_before")


def collect_states(spec: str, agents: int, seeds: list[int], out: Path, every: int = 1,
                   scenario: dict | None = None, progress=None) -> Path:
    """Run `spec`'s team (a learned planner) on `seeds` in process and keep every
    `every`-th decision's state: the frozen encoder's condition, where the agent stands,
    its remaining budget, the warm guess its next proposals start from, the belief's
    measurement points and grid mean, the peers' planned points, and the frames t-1 and t
    the encoder read (with the episode's roadmap encoding and attention mask), so that the
    encoder can be trained too. One .npz a call (flat arrays and offsets; never pickled)."""
    from agent_node.core.episode import run_episode
    from agent_node.core.planner import peer_virtual_points
    from agent_node.planners import make_planner
    from belief_service.core.scenario import Scenario

    sc = Scenario(**{**(scenario or {}), "agents": agents})
    rows: dict[str, list] = {k: [] for k in (*PER_STATE, "measured", "peers")}
    roadmaps: dict[str, list] = {"pos_enc": [], "allowed": []}  # an episode's
    count = 0
    gp_meta: dict = {}
    before: dict[int, tuple] = {}  # each planner's frame at its last decision
    episode = [0]  # the index of the episode being played

    def keep(planner, obs, warm) -> None:
        nonlocal count
        frame = (planner.frame.node_feats, planner.frame.agent_feats)
        prev = before.get(id(planner), frame)  # the planner's frame t-1 (t at its first)
        before[id(planner)] = frame
        if len(roadmaps["pos_enc"]) == episode[0]:  # the episode's first decision
            roadmaps["pos_enc"].append(planner.pos_enc.numpy())
            bias = planner.mask_bias
            n = len(planner.pos_enc)
            roadmaps["allowed"].append(np.ones((n, n), bool) if bias is None
                                       else (bias == 0).numpy())
        count += 1
        if (count - 1) % every:
            return
        gp = obs.belief
        gp_meta.update(grid=np.asarray(gp.grid, float), length_scale=gp.length_scale,
                       prior_var=gp.prior_var, noise_var=gp.noise_var)
        rows["episode"].append(episode[0])
        rows["node"].append(frame[0])
        rows["agent"].append(frame[1])
        rows["node_before"].append(prev[0])
        rows["agent_before"].append(prev[1])
        rows["cond"].append(planner.condition.numpy()[0])
        rows["position"].append(np.asarray(obs.position, float))
        rows["remaining"].append(float(obs.remaining))
        rows["has_guess"].append(warm is not None)
        rows["guess"].append(np.zeros((planner.policy.denoiser.horizon, 2), np.float32)
                             if warm is None else warm[0][0].numpy())
        rows["measured"].append(np.asarray(obs.belief.X, float).reshape(-1, 2))
        rows["peers"].append(peer_virtual_points(obs.peers))
        rows["grid_mean"].append(np.asarray(obs.belief.grid_mean, float))

    for i, s in enumerate(seeds):
        episode[0] = i
        before.clear()
        planners = [make_planner(spec) for _ in range(agents)]
        for p in planners:
            p.plan = recording(p, keep)
        n0 = len(rows["cond"])
        run_episode(sc, s, planners, planner_name=spec)
        rows["seed"].extend([s] * (len(rows["cond"]) - n0))
        rows["agents"].extend([agents] * (len(rows["cond"]) - n0))
        if progress:
            progress(s)
    arrays = {k: np.asarray(rows[k]) for k in PER_STATE}
    arrays.update({k: np.asarray(v) for k, v in roadmaps.items()})
    for k in ("measured", "peers"):
        arrays[f"{k}_offsets"] = np.cumsum([0] + [len(a) for a in rows[k]])
        arrays[k] = (np.vstack(rows[k]) if rows[k] else np.zeros((0, 2))).reshape(-1, 2)
    arrays["grid"] = gp_meta.pop("grid")
    meta = {"planner": spec, "agents": agents, "seeds": [seeds[0], seeds[-1]],
            "every": every, "scenario": sc.model_dump(), "states": len(rows["cond"]),
            "gp": gp_meta}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write(out, lambda p: np.savez_compressed(open(p, "wb"), **arrays))
    return out


def recording(planner, keep):
    """planner.plan, keeping (planner, observation, warm guess) after each decision: the
    guess is read before the plan replaces it, the condition after the encoder made it."""
    inner = planner.plan

    def plan(obs):
        warm = planner._warm_guesses(obs.position)
        out = inner(obs)
        keep(planner, obs, warm)
        return out

    return plan


class States:
    """Decision states of one or more `collect_states` files."""

    def __init__(self, paths: list[Path]):
        self.parts = [dict(np.load(p, allow_pickle=False)) for p in paths]
        self.meta = [json.loads(bytes(d["meta"]).decode()) for d in self.parts]
        self.index = [(i, j) for i, d in enumerate(self.parts) for j in range(len(d["cond"]))]

    def __len__(self) -> int:
        return len(self.index)

    def get(self, k: int) -> dict:
        i, j = self.index[k]
        d, sc = self.parts[i], self.meta[i]["scenario"]
        mo, po = d["measured_offsets"], d["peers_offsets"]
        return {"cond": d["cond"][j], "position": d["position"][j],
                "remaining": float(d["remaining"][j]), "guess": d["guess"][j],
                "has_guess": bool(d["has_guess"][j]),
                "measured": d["measured"][mo[j]:mo[j + 1]], "peers": d["peers"][po[j]:po[j + 1]],
                "grid_mean": d["grid_mean"][j], "seed": int(d["seed"][j]),
                "agents": int(d["agents"][j]), "scenario": sc, "grid": d["grid"],
                "gp": self.meta[i]["gp"], "frames": (d["node_before"][j], d["agent_before"][j],
                                                     d["node"][j], d["agent"][j]),
                "pos_enc": d["pos_enc"][d["episode"][j]],
                "allowed": d["allowed"][d["episode"][j]]}


def state_score(state: dict) -> ScoreState:
    sc, gp = state["scenario"], state["gp"]
    return score_state(state["measured"], state["peers"], state["grid"], state["grid_mean"],
                       gp["length_scale"], gp["prior_var"], gp["noise_var"], sc["mu_th"],
                       sc["beta"])


# --------------------------------------------------------------------------- training
@dataclass
class RewardConfig:
    steps: int = 1500
    batch: int = 16  # decisions a step
    candidates: int = 32  # proposals a decision (the planner's count)
    lr: float = 3e-4
    warmup: int = 20
    grad_clip: float = 1.0
    eval_every: int = 250
    eval_seeds: list[int] = field(default_factory=lambda: list(range(100, 120)))
    eval_agents: int = 3
    best_weight: float = 0.5  # of the proposals' soft best in the loss (the rest: their mean)
    temperature: float = 0.01  # of the soft best, in relative trace
    train_encoder: bool = True  # the encoder too, from the recorded frames
    held_out: int = 200  # recorded decisions kept out of training, for the offline check
    # Conditioned states kept between steps (a 20-agent one is MBs: its factor and grid
    # rows); past this, the oldest are dropped and rebuilt when drawn again.
    cache_gb: float = 4.0
    seed: int = 0
    max_minutes: float | None = None


def proposals(den, ddpm, cond: torch.Tensor, guess: torch.Tensor | None, n: int,
              warm: int, level: int, gen: torch.Generator) -> torch.Tensor:
    """The planner's one call (`DirectSampler`), with gradient: n candidates' x0, the last
    `warm` from the guess noised to `level`."""
    from agent_node.policy.samplers import _enter_warm

    x = torch.randn((n, den.horizon, den.action_dim), generator=gen)
    k = torch.full((1, n), ddpm.n_steps - 1, dtype=torch.long)
    if guess is not None and warm:
        x = _enter_warm(ddpm, x, guess.expand(warm, *guess.shape), level, 1, n, gen)
        k[:, n - warm:] = level
    x0 = den(x, k.view(-1), cond.expand(n, -1))
    return x0.clamp(-ddpm.clip_sample, ddpm.clip_sample)


def condition(policy, state: dict, train_encoder: bool) -> torch.Tensor:
    """(1, 2d): the recorded condition, or the encoder's of the recorded frames t-1 and t
    (with gradient)."""
    if not train_encoder:
        return torch.from_numpy(state["cond"]).float()[None]
    node_b, agent_b, node, agent = (torch.from_numpy(a) for a in state["frames"])
    pos = torch.from_numpy(state["pos_enc"])
    allowed = torch.from_numpy(state["allowed"])
    z = policy.encoder.graph(torch.stack([node_b, node]), pos, torch.stack([agent_b, agent]),
                             allowed)
    return torch.cat([z[0], z[1]])[None]


def decision_loss(den, policy, state: dict, st: ScoreState, cfg: RewardConfig,
                  gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss (the proposals' traces relative to the trace before them: their mean, and
    with `best_weight` their soft best, which pulls on the best few), and the relative
    traces themselves (no gradient)."""
    plan = policy.planning
    cond = condition(policy, state, cfg.train_encoder)
    guess = torch.from_numpy(state["guess"]).float() if state["has_guess"] else None
    x0 = proposals(den, policy.ddpm, cond, guess, cfg.candidates, plan.warm_candidates,
                   plan.warm_level, gen)
    deltas = x0.double() * policy.config.action_scale
    start = torch.from_numpy(state["position"])
    way = walk_t(start, deltas, state["scenario"]["spacing"])
    tr = traces_t(st, way, within_budget(start, way, state["remaining"]))
    base = max(st.trace, 1e-12)
    rel = tr / base
    loss = rel.mean()
    if cfg.best_weight:
        soft = torch.softmax(-rel.detach() / cfg.temperature, 0)
        loss = (1 - cfg.best_weight) * loss + cfg.best_weight * (soft * rel).sum()
    return loss, rel.detach()


def offline_check(den, policy, states: States, ids: list[int], cfg: RewardConfig,
                  scores: dict) -> dict:
    """On held-out decisions: the best of the proposals and their mean, relative to the
    trace before them, beside the best of as many random heading walks (`shoot`'s cold
    walks) scored the same way."""
    from agent_node.planners.shoot import cold_walks

    gen = torch.Generator().manual_seed(12345)
    rng = np.random.default_rng(12345)
    best, mean, walks = [], [], []
    with torch.no_grad():
        for k in ids:
            s = states.get(k)
            st = scores[k]
            _, rel = decision_loss(den, policy, s, st, cfg, gen)
            best.append(float(rel.min()))
            mean.append(float(rel.mean()))
            w = torch.from_numpy(cold_walks(rng, s["position"], cfg.candidates,
                                            den.horizon, s["scenario"]["spacing"]))
            tr = traces_t(st, w, within_budget(torch.from_numpy(s["position"]), w,
                                               s["remaining"]))
            walks.append(float(tr.min()) / max(st.trace, 1e-12))
    return {"proposals_best": float(np.mean(best)), "proposals_mean": float(np.mean(mean)),
            "walks_best": float(np.mean(walks))}


def train_reward(init: Path, state_files: list[Path], out: Path, cfg: RewardConfig,
                 progress=None) -> dict:
    """Fine-tune `init`'s U-Net (a one-call x0 proposer) through the score; writes
    out/last, out/best (by the validation episodes' mean trace), train_log.csv."""
    from trainer.bc import evaluate

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    policy = load_checkpoint(init)
    if policy.config.prediction != "x0" or policy.planning.sampler != "direct":
        raise ValueError(f"{init} does not propose in one call (prediction x0, sampler "
                         "direct): reward fine-tuning trains that call")
    den = policy.denoiser
    den.train()
    for p in policy.encoder.parameters():
        p.requires_grad_(cfg.train_encoder)
    params = list(den.parameters()) + (list(policy.encoder.parameters())
                                       if cfg.train_encoder else [])
    states = States(state_files)
    ids = rng.permutation(len(states))
    held, train = [int(i) for i in ids[:cfg.held_out]], ids[cfg.held_out:]
    held_set = set(held)
    scores: dict[int, ScoreState] = {}  # in the order they were built
    cached = 0  # their bytes

    def score_of(k: int) -> ScoreState:
        nonlocal cached
        if k not in scores:
            scores[k] = state_score(states.get(k))
            cached += scores[k].nbytes
            while cached > cfg.cache_gb * 2**30:  # the held-out ones are kept
                old = next((o for o in scores if o not in held_set), None)
                if old is None or old == k:
                    break
                cached -= scores.pop(old).nbytes
        return scores[k]

    for k in held:
        score_of(k)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    gen = torch.Generator().manual_seed(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.csv"
    fields = ["step", "loss", "best_rel", "proposals_best", "proposals_mean", "walks_best",
              "val_trace", "wall_s"]
    log = open(log_path, "w", newline="")
    writer = csv.DictWriter(log, fieldnames=fields)
    writer.writeheader()
    started = time.time()
    best_trace = math.inf

    def checkpoint(step: int, where: Path, extra: dict) -> None:
        den.eval()
        save_checkpoint(where, encoder=policy.encoder, denoiser=den, config=policy.config,
                        planning=policy.planning,
                        training={**policy.meta.get("training", {}),
                                  "reward": {**asdict(cfg), "init": str(init), "step": step,
                                             "states": len(states),
                                             "state_files": [str(p) for p in state_files]}},
                        evaluation=extra)
        den.train()

    def evaluate_now(step: int, loss: float, best_rel: float) -> None:
        nonlocal best_trace
        den.eval()
        off = offline_check(den, policy, states, held, cfg, scores)
        row = {"step": step, "loss": loss, "best_rel": best_rel, **off, "val_trace": "",
               "wall_s": round(time.time() - started, 1)}
        if cfg.eval_seeds:
            checkpoint(step, out / "last", off)
            ev = evaluate(out / "last", cfg.eval_seeds, cfg.eval_agents)
            row["val_trace"] = ev["trace_mean"]
            if ev["trace_mean"] < best_trace:
                best_trace = ev["trace_mean"]
                checkpoint(step, out / "best", {**off, "validation": ev})
        writer.writerow(row)
        log.flush()
        if progress:
            progress(row)
        den.train()

    evaluate_now(0, float("nan"), float("nan"))
    step = 0
    for step in range(1, cfg.steps + 1):
        lr = cfg.lr * min(1.0, step / max(1, cfg.warmup))
        for g in opt.param_groups:
            g["lr"] = lr
        batch = rng.choice(train, size=cfg.batch, replace=False)
        opt.zero_grad()
        total, best = 0.0, 0.0
        for k in batch:
            k = int(k)
            loss, rel = decision_loss(den, policy, states.get(k), score_of(k), cfg, gen)
            (loss / cfg.batch).backward()
            total += float(loss.detach()) / cfg.batch
            best += float(rel.min()) / cfg.batch
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            evaluate_now(step, total, best)
        if cfg.max_minutes and time.time() - started > 60 * cfg.max_minutes:
            evaluate_now(step, total, best)
            break
    checkpoint(step, out / "last", {})
    log.close()
    summary = {"steps": step, "wall_time_s": time.time() - started, "best_val_trace":
               best_trace, "states": len(states)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
