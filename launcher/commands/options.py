"""CLI plumbing shared by every command: scenario flags, list parsing, clear errors."""

from __future__ import annotations

import copy
import functools
import inspect
from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError

from belief_service.core.scenario import Scenario, parse_seeds

# Every Scalar Scenario field except `agents` (commands take their own team-size flag);
# the field source is a table of a scenario file (--scenario).
SCENARIO_FLAGS = [f for f in Scenario.model_fields if f not in ("agents", "field")]


def flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def bad(param: str, message: str) -> typer.BadParameter:
    return typer.BadParameter(message, param_hint=f"'{param}'")


def with_scenario_options(func):
    """Add --scenario FILE and one --flag per Scenario field to a command (one place, every
    command). Flags override the file, in its units; a command's `agents` option, when not
    given, takes the file's team size. The command gets `scenario_overrides`: the resolved
    scenario (unit-square terms, the field source checked), without `agents`."""
    sig = inspect.signature(func)
    params = [p for p in sig.parameters.values() if p.name != "scenario_overrides"]
    agents_default = None
    for i, p in enumerate(params):
        if p.name == "agents" and isinstance(p.default, typer.models.OptionInfo):
            info = copy.copy(p.default)
            agents_default, info.default = info.default, None
            info.help = f"{info.help} (default: {agents_default}, or the scenario file's)"
            params[i] = p.replace(default=info, annotation=Optional[p.annotation])
    params.append(inspect.Parameter(
        "scenario_file", inspect.Parameter.KEYWORD_ONLY,
        default=typer.Option(None, "--scenario", help="a scenario file (TOML, docs/FIELDS.md); "
                             "the flags below override it", rich_help_panel="Scenario"),
        annotation=Optional[Path]))
    for name in SCENARIO_FLAGS:
        info = Scenario.model_fields[name]
        params.append(inspect.Parameter(
            name, inspect.Parameter.KEYWORD_ONLY,
            default=typer.Option(None, flag(name), help=f"{info.description} "
                                 f"(default: {info.default})", rich_help_panel="Scenario"),
            annotation=Optional[type(info.default)],
        ))

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        flags = {k: kwargs.pop(k) for k in SCENARIO_FLAGS if kwargs.get(k) is not None}
        for k in SCENARIO_FLAGS:
            kwargs.pop(k, None)
        resolved, file_agents = scenario_option(kwargs.pop("scenario_file", None), flags)
        # A family draws the team size unless the command fixes it.
        if agents_default is not None and kwargs.get("agents") is None and not kwargs.get(
                "family"):
            team = file_agents if file_agents is not None else agents_default
            kwargs["agents"] = type(agents_default)(team)
        return func(*args, scenario_overrides=resolved, **kwargs)

    wrapper.__signature__ = sig.replace(parameters=params)
    return wrapper


def scenario_option(path: Path | None, flags: dict) -> tuple[dict, int | None]:
    """A scenario file and the flags over it, resolved (belief_service/core/scenario_file.py);
    a problem names the flag when a flag caused it, else --scenario and the file."""
    from belief_service.core.scenario_file import ScenarioError, load

    try:
        return load(path, flags)
    except ScenarioError as e:
        param = flag(e.key) if e.key in flags else ("--scenario" if path else flag(e.key
                                                                                 or "agents"))
        raise bad(param, str(e)) from None


def members_option(family: str | None, suite: str | None, scenario: dict | None = None):
    """--family NAME (or FILE.toml, its lengths in the scenario's units) / --suite NAME ->
    (bench members or None, the default seeds)."""
    from belief_service.core import family as families
    from belief_service.core.scenario_file import ScenarioError

    if family is not None and suite is not None:
        raise bad("--suite", "give a suite or a family, not both")
    try:
        if family is not None:
            fam = families.family(family, (scenario or {}).get("extent", 1.0))
            return [families.Member(fam.name, family=fam)], "0-99"
        if suite is not None:
            s = families.SUITE_SEEDS
            return families.suite(suite), f"{s.start}-{s.stop - 1}"
    except ScenarioError as e:  # a suite's raster member whose file is missing or bad
        raise bad("--suite", str(e)) from None
    except ValueError as e:
        raise bad("--family" if family is not None else "--suite", str(e)) from None
    return None, "0-99"


def make_scenario(overrides: dict, agents: int = 3) -> Scenario:
    """Build the Scenario, turning a validation error into one naming the flag."""
    try:
        return Scenario(agents=agents, **overrides)
    except ValidationError as e:
        err = e.errors()[0]
        field = str(err["loc"][0]) if err["loc"] else "agents"
        name = "--agents" if field == "agents" else flag(field)
        raise bad(name, err["msg"]) from None


def seeds_option(text: str, param: str = "--seeds") -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as e:
        raise bad(param, str(e)) from None


def seeds_for_option(items: list[str], specs: list[str], seeds: list[int],
                     param: str = "--seeds-for") -> dict[str, list[int]]:
    """`PLANNER=SEEDS` items: a planner of the bench that runs on fewer of its seeds. The
    split is at the last `=`, since a planner spec may hold options (`aid@candidates=64`)."""
    own: dict[str, list[int]] = {}
    for item in items:
        spec, eq, text = item.rpartition("=")
        if not eq or not spec:
            raise bad(param, f"{item!r} is not PLANNER=SEEDS (e.g. rigtree-naive=0-9)")
        if spec not in specs:
            raise bad(param, f"{spec!r} is not among --planners")
        own[spec] = seeds_option(text, param)
        extra = sorted(set(own[spec]) - set(seeds))
        if extra:
            raise bad(param, f"{spec!r}'s seeds {extra} are not among --seeds")
    return own


def int_list(text: str, param: str, minimum: int = 1) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise bad(param, f"{text!r} is not a comma-separated list of integers") from None
    if not values:
        raise bad(param, "empty list")
    for v in values:
        if v < minimum:
            raise bad(param, f"{v} is below the minimum {minimum}")
    return values


def planner_list(text: str, param: str = "--planners") -> list[str]:
    from agent_node.planners import LEARNED, parse_spec, split_options, split_specs

    specs = split_specs(text)
    if not specs:
        raise bad(param, "empty planner list")
    for s in specs:
        try:
            name, ckpt = parse_spec(s)
        except ValueError as e:
            raise bad(param, str(e)) from None
        if name in LEARNED:
            check_checkpoint(name, ckpt, param, split_options(s)[1])
    return specs


def check_checkpoint(name: str, ckpt: str | None, param: str,
                     options: dict[str, str] | None = None) -> None:
    """Refuse a learned planner whose checkpoint cannot be loaded, or whose planning
    options do not fit it, saying why."""
    from agent_node.planners.diffusion import resolve_checkpoint
    from agent_node.policy.checkpoint import CheckpointError, load_checkpoint
    from agent_node.policy.planning import PlanningError

    if name == "intentmaipp":
        from agent_node.planners.intentmaipp import IntentMAIPPPlanner

        try:
            IntentMAIPPPlanner.from_spec(name, ckpt, options)
        except (CheckpointError, PlanningError) as e:
            raise bad(param, str(e)) from None
        return
    try:
        policy = load_checkpoint(resolve_checkpoint(name, ckpt))
        policy.planning.with_options(options or {}).check_policy(
            policy.config.horizon, policy.config.denoise_steps, policy.config.prediction)
    except (CheckpointError, PlanningError) as e:
        raise bad(param, str(e)) from None


def planning_option(text: Optional[str], param: str):
    """--planning KEY=VALUE,... -> PlanningConfig (None when not given)."""
    if text is None:
        return None
    from agent_node.policy.planning import DEFAULT, PlanningError, parse_options

    try:
        return DEFAULT.with_options(parse_options(text))
    except PlanningError as e:
        raise bad(param, str(e)) from None


def warn_seed_range(seeds: list[int], allowed: range, purpose: str) -> None:
    """Seeds outside their docs/DESIGN.md range are allowed but said out loud."""
    outside = [s for s in seeds if s not in allowed]
    if outside:
        typer.echo(f"warning: {len(outside)} seeds outside the {purpose} range "
                   f"{allowed.start}-{allowed.stop - 1} (e.g. {outside[0]})", err=True)
    if any(s >= 10000 for s in seeds):
        raise bad("--seeds", "seeds from 10000 up are reserved: never train or tune on them")


def check_connect(connect: str) -> str:
    if not connect.startswith(("tcp/", "udp/", "quic/", "tls/")):
        raise bad("--connect", f"{connect!r} is not an endpoint like tcp/HOST:PORT")
    return connect


def check_team_option(team: str) -> str:
    import intent_proto as ip

    try:
        return ip.keys.check_team(team)
    except ValueError as e:
        raise bad("--team", str(e)) from None


def port_option(text: str, param: str = "--port") -> int:
    """A port number, or `auto` (0: a free one)."""
    if text.strip().lower() == "auto":
        return 0
    try:
        port = int(text)
    except ValueError:
        raise bad(param, f"{text!r} is not a port number or 'auto'") from None
    if not 0 <= port <= 65535:
        raise bad(param, f"{port} is not in 0-65535")
    return port
