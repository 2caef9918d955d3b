"""Every registered planner has the whole Planner protocol (agent_node/core/planner.py),
so that the engine and the agent node call it without probing; a learned one can swap."""

import inspect

import pytest

from agent_node.core.planner import LearnedPlanner, Planner
from agent_node.planners import NAMES, make_planner


def members(protocol) -> set[str]:
    return {n for n, _ in inspect.getmembers(protocol) if not n.startswith("_")} | set(
        getattr(protocol, "__annotations__", {}))


@pytest.mark.parametrize("spec", NAMES)
def test_planner_has_the_protocol(spec):
    planner = make_planner(spec)
    missing = sorted(n for n in members(Planner) if not hasattr(planner, n))
    assert not missing, f"{spec} lacks {missing}"
    assert isinstance(planner.needs_roadmap, bool) and isinstance(planner.version, str)
    if planner.learned:
        assert callable(getattr(planner, "swap", None)), f"{spec} is learned but cannot swap"
        assert not sorted(n for n in members(LearnedPlanner) if not hasattr(planner, n))
    else:
        assert planner.version == planner.name
