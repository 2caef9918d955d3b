"""Planner registry: a spec on the CLI is NAME[:CHECKPOINT_DIR][@KEY=VALUE,...] (docs/DESIGN.md;
the options override a learned planner's planning settings, agent_node/policy/planning.py).
"""

from __future__ import annotations

import re

from agent_node.core.planner import Observation, Plan, Planner

BUILTIN = ("rigtree", "rigtree-pm", "rigtree-naive", "greedy", "random", "shoot", "cem")
SEARCH = ("shoot", "cem")  # ShootPlanner's names; cem starts from shoot.CEM's settings
LEARNED = ("diffusion", "diffusion-ft", "diffusion-im", "diffusion-im-ft", "aid", "aid-reward",
           "aid-onestep", "aid-ddim", "aid-fast", "aid-search", "aid-search-fast", "intentmaipp")
NAMES = BUILTIN + LEARNED
EXTERNAL = "py"  # py:MODULE:CLASS or py:FILE.py:CLASS, a planner of your own (external.py)
# A name never changes what it runs: a retired one is refused, naming its successor.
RETIRED = {"aid-fast-v1": ("aid-fast", "the first aid-fast, a 5-call distilled U-Net, version "
                           "72a64ca76bbc; its weights are in git history, commit ad09154")}
_OPTION = re.compile(r"^[a-z_]+=")  # a list item that continues the previous spec's options


def split_options(spec: str) -> tuple[str, dict[str, str]]:
    """'aid:DIR@candidates=16,virtual=mean' -> ('aid:DIR', {...}); checked, not applied."""
    from agent_node.policy.planning import PlanningError, parse_options

    base, sep, text = spec.strip().rpartition("@")
    if not sep:
        return spec.strip(), {}
    try:
        options = parse_options(text)
    except PlanningError as e:
        raise ValueError(f"planner spec {spec!r}: {e}") from None
    return base, options


def parse_spec(spec: str) -> tuple[str, str | None]:
    base, options = split_options(spec)
    name, sep, ckpt = base.partition(":")
    if name in RETIRED:
        successor, what = RETIRED[name]
        raise ValueError(f"planner {name!r} is retired ({what}); use {successor!r}")
    if name == EXTERNAL:
        from agent_node.planners.external import load_class

        if options:
            raise ValueError(f"planner spec {spec!r}: a py: planner takes no planning options")
        load_class(ckpt)
        return name, ckpt
    if name not in NAMES:
        raise ValueError(f"unknown planner {name!r} (choose from {', '.join(NAMES)})")
    if sep and not ckpt:
        raise ValueError(f"planner spec {spec!r} has an empty checkpoint path")
    if ckpt and name not in LEARNED:
        raise ValueError(f"planner {name!r} takes no checkpoint (got {spec!r})")
    if options and name in SEARCH:
        from agent_node.planners.shoot import ShootError

        try:
            search_config(name, options)
        except ShootError as e:
            raise ValueError(f"planner spec {spec!r}: {e}") from None
    elif options:
        if name not in LEARNED:
            raise ValueError(f"planner {name!r} takes no planning options (got {spec!r})")
        from agent_node.policy.planning import DEFAULT, PlanningError

        try:  # the field names and values; the checkpoint-dependent checks come at load
            DEFAULT.with_options(options)
        except PlanningError as e:
            raise ValueError(f"planner spec {spec!r}: {e}") from None
    return name, (ckpt or None)


def search_config(name: str, options: dict[str, str]):
    """The ShootConfig of `shoot` or `cem` with a spec's options applied."""
    from agent_node.planners.shoot import CEM, ShootConfig

    return ShootConfig.from_options(options, CEM if name == "cem" else None)


def split_specs(text: str) -> list[str]:
    """A comma-separated list of specs, where 'a@candidates=16,virtual=mean,greedy' keeps
    'virtual=mean' with its spec: an item starting KEY= continues the one before (planner
    names never contain '=')."""
    specs: list[str] = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        if _OPTION.match(item) and specs and "@" in specs[-1]:
            specs[-1] += "," + item
        else:
            specs.append(item)
    return specs


def make_planner(spec: str) -> Planner:
    """Build a planner from its spec. Torch is imported only for the learned ones."""
    name, ckpt = parse_spec(spec)
    if name == EXTERNAL:
        from agent_node.planners.external import make

        return make(ckpt)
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
    if name in SEARCH:
        from agent_node.planners.shoot import ShootPlanner

        return ShootPlanner(name, search_config(name, split_options(spec)[1]))
    if name == "intentmaipp":
        from agent_node.planners.intentmaipp import IntentMAIPPPlanner

        return IntentMAIPPPlanner.from_spec(name, ckpt, options=split_options(spec)[1])
    from agent_node.planners.diffusion import DiffusionPlanner

    return DiffusionPlanner.from_spec(name, ckpt, options=split_options(spec)[1])


__all__ = ["NAMES", "Observation", "Plan", "Planner", "make_planner", "parse_spec",
           "split_options", "split_specs"]
