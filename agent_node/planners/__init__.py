"""Planner registry: a spec on the CLI is NAME[:CHECKPOINT_DIR] (DESIGN.md)."""

from __future__ import annotations

from agent_node.planners.base import Observation, Plan, Planner

BUILTIN = ("rigtree", "rigtree-pm", "rigtree-naive", "greedy", "random")
LEARNED = ("diffusion", "diffusion-ft")
NAMES = BUILTIN + LEARNED


def parse_spec(spec: str) -> tuple[str, str | None]:
    name, sep, ckpt = spec.strip().partition(":")
    if name not in NAMES:
        raise ValueError(f"unknown planner {name!r} (choose from {', '.join(NAMES)})")
    if sep and not ckpt:
        raise ValueError(f"planner spec {spec!r} has an empty checkpoint path")
    if ckpt and name not in LEARNED:
        raise ValueError(f"planner {name!r} takes no checkpoint (got {spec!r})")
    return name, (ckpt or None)


def make_planner(spec: str) -> Planner:
    """Build a planner from its spec. Torch is imported only for the learned ones."""
    name, ckpt = parse_spec(spec)
    if name in ("rigtree", "rigtree-pm", "rigtree-naive"):
        from agent_node.planners.rigtree import RigTreePlanner

        return RigTreePlanner(name, virtual="mean" if name == "rigtree-pm" else "zero",
                              naive=name == "rigtree-naive")
    if name == "greedy":
        from agent_node.planners.greedy import GreedyPlanner

        return GreedyPlanner()
    if name == "random":
        from agent_node.planners.random import RandomPlanner

        return RandomPlanner()
    from agent_node.planners.diffusion import DiffusionPlanner

    return DiffusionPlanner.from_spec(name, ckpt)


__all__ = ["NAMES", "Observation", "Plan", "Planner", "make_planner", "parse_spec"]
