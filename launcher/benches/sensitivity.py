"""Which inputs a diffusion planner's network responds to: at every decision of one episode,
the mean squared change of the denoiser's first call when one input of frame t is hidden
(as planning `blind` and `peer_intents=ignored` hide it), beside the output's variance
across the noise it starts from. An input whose change is far below that variance barely
moves the proposals; the planning ablation (docs/BENCHMARKS.md section 7) says whether the
score needs it. One-call (x0-predicting) checkpoints only: a noise-predicting denoiser's
first call at the top noise level returns mostly the noise it was given, whatever it sees.

    python -m launcher.benches.sensitivity --planner aid --agents 3 --seed 100
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from agent_node.core.episode import run_episode
from agent_node.planners import make_planner
from agent_node.planners.diffusion import DiffusionPlanner
from agent_node.policy.observation import Frame, blind_frame
from belief_service.core.scenario import Scenario

HIDDEN = ("mean", "std", "budget", "position", "intent")
INTENT_COLUMN = 4  # the node feature of the peers' fused intent


def hidden_inputs(node: torch.Tensor, agent: torch.Tensor, budget: float) -> dict:
    """(node (1, N, 5), agent (1, 4)) with each input of HIDDEN hidden in turn."""
    frame = Frame(node[0].numpy(), agent[0].numpy())
    out = {}
    for what in HIDDEN:
        if what == "intent":
            hidden = Frame(frame.node_feats.copy(), frame.agent_feats)
            hidden.node_feats[:, INTENT_COLUMN] = 0.0
        else:
            hidden = blind_frame(frame, what, budget)
        out[what] = (torch.from_numpy(hidden.node_feats)[None],
                     torch.from_numpy(hidden.agent_feats)[None])
    return out


def sensitivity(spec: str, scenario: Scenario, seed: int, draws: int = 32) -> dict[str, float]:
    """Per input, the mean over the episode's decisions of the squared change of the
    denoiser's output (same noise, noise level the chain starts from) when it is hidden;
    "noise": the output's variance across the draws with nothing hidden."""
    planners = [make_planner(spec) for _ in range(scenario.agents)]
    if not all(isinstance(p, DiffusionPlanner) for p in planners):
        raise SystemExit(f"--planner {spec!r} is not a diffusion planner")
    policy = planners[0].policy
    if policy.config.prediction != "x0":
        raise SystemExit(f"--planner {spec!r} predicts the noise: this bench measures one-call "
                         "(x0-predicting) checkpoints, such as aid's")
    unet = policy.denoiser.eval()
    noise = torch.randn(draws, unet.horizon, unet.action_dim,
                        generator=torch.Generator().manual_seed(seed))
    level = torch.full((draws,), policy.config.denoise_steps - 1, dtype=torch.long)
    rows: list[dict[str, float]] = []

    def watch(planner: DiffusionPlanner):
        condition = planner._condition

        def measured(encoder, key, node, agent):
            before = planner.previous.get(key)  # frame t-1's embedding, as the planner has it
            with torch.inference_mode():
                def output(n, a):
                    z = encoder.graph(n, planner.pos_enc, a, planner.mask_bias)
                    cond = torch.cat([z if before is None else before, z], dim=-1)
                    return unet(noise, level, cond.expand(draws, -1))

                base = output(node, agent)
                row = {what: float((output(n, a) - base).pow(2).mean())
                       for what, (n, a) in hidden_inputs(node, agent, scenario.budget).items()}
                row["noise"] = float(base.var(dim=0).mean())
            rows.append(row)
            return condition(encoder, key, node, agent)

        planner._condition = measured

    for p in planners:
        watch(p)
    run_episode(scenario, seed, planners, spec)
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} | {"decisions": len(rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--planner", default="aid", help="a diffusion planner's spec")
    ap.add_argument("--agents", type=int, default=3, help="team size")
    ap.add_argument("--seed", type=int, default=100, help="the episode's seed")
    ap.add_argument("--draws", type=int, default=32, help="noise draws a decision")
    args = ap.parse_args(argv)
    if args.agents < 1 or args.draws < 2:
        ap.error("--agents must be >= 1 and --draws >= 2")
    torch.set_num_threads(1)
    print(json.dumps(sensitivity(args.planner, Scenario(agents=args.agents), args.seed,
                                 args.draws)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
