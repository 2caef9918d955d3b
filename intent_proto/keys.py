"""The bus key layout of docs/DESIGN.md ("Bus"): one function a key, so that no one formats
keys by hand.

    aid/<team>/control                     aid/<team>/world/measure/<id>
    aid/<team>/agent/<id>/<kind>           aid/<team>/score
    aid/<team>/alive/<role>/<id>           aid/train/<run>/{rollout/<worker>,ack/<worker>,policy}

Names (teams, roles, runs, workers) are non-empty ``[A-Za-z0-9_-]``, which also keeps zenoh's
wildcard characters (``*``, ``$``, ``?``, ``#``) out of them; ids are integers >= 0.
"""

from __future__ import annotations

import operator
import re

ROOT = "aid"
TRAIN = "train"  # aid/train/... holds the training keys, so no team may be called that
AGENT_KINDS = ("odom", "measurements", "intent", "stats", "swap", "history")

_NAME = re.compile(r"[A-Za-z0-9_-]+")


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a valid key segment, else raise ValueError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"{what} must be a non-empty string of [A-Za-z0-9_-], got {name!r}")
    return name


def check_team(team: str) -> str:
    check_name(team, "team")
    if team == TRAIN:
        raise ValueError(f"team name {TRAIN!r} is reserved for the training keys")
    return team


def check_id(value: int, what: str = "agent id") -> int:
    """Return ``value`` as an int if it is an integer >= 0 (numpy ints too; bools are not ids)."""
    try:
        if isinstance(value, bool):
            raise TypeError
        number = operator.index(value)
    except TypeError:
        raise ValueError(f"{what} must be an integer >= 0, got {value!r}") from None
    if number < 0:
        raise ValueError(f"{what} must be an integer >= 0, got {value!r}")
    return number


def _check_kind(kind: str) -> str:
    if kind not in AGENT_KINDS:
        raise ValueError(f"agent key kind must be one of {AGENT_KINDS}, got {kind!r}")
    return kind


# --- team keys -------------------------------------------------------------------------------


def control(team: str) -> str:
    return f"{ROOT}/{check_team(team)}/control"


def agent_key(team: str, agent_id: int, kind: str) -> str:
    """``aid/<team>/agent/<id>/<kind>`` for one of AGENT_KINDS."""
    return f"{ROOT}/{check_team(team)}/agent/{check_id(agent_id)}/{_check_kind(kind)}"


def odom(team: str, agent_id: int) -> str:
    return agent_key(team, agent_id, "odom")


def measurements(team: str, agent_id: int) -> str:
    return agent_key(team, agent_id, "measurements")


def intent(team: str, agent_id: int) -> str:
    return agent_key(team, agent_id, "intent")


def stats(team: str, agent_id: int) -> str:
    return agent_key(team, agent_id, "stats")


def swap(team: str, agent_id: int) -> str:
    return agent_key(team, agent_id, "swap")


def history(team: str, agent_id: int) -> str:
    """The queryable an agent answers with a batch or intent it sent (asked again)."""
    return agent_key(team, agent_id, "history")


def history_wildcard(team: str) -> str:
    return agent_wildcard(team, "history")


def world_measure(team: str, agent_id: int | None = None) -> str:
    """Agent `agent_id`'s measurement queryable (the world answers each on its own key, so
    the router's policy proves who asks); without an id, the prefix of them all."""
    base = f"{ROOT}/{check_team(team)}/world/measure"
    return base if agent_id is None else f"{base}/{check_id(agent_id)}"


def world_measure_wildcard(team: str) -> str:
    return f"{world_measure(team)}/*"


def score(team: str) -> str:
    return f"{ROOT}/{check_team(team)}/score"


def alive(team: str, role: str, node_id: int) -> str:
    """Liveliness token of one process, e.g. ``aid/t/alive/agent/3`` or ``aid/t/alive/world/0``."""
    return f"{ROOT}/{check_team(team)}/alive/{check_name(role, 'role')}/{check_id(node_id, 'id')}"


def agent_wildcard(team: str, kind: str) -> str:
    """``aid/<team>/agent/*/<kind>``: every agent's key of one kind."""
    return f"{ROOT}/{check_team(team)}/agent/*/{_check_kind(kind)}"


def alive_wildcard(team: str) -> str:
    """``aid/<team>/alive/**``: every liveliness token of the team."""
    return f"{ROOT}/{check_team(team)}/alive/**"


# --- training keys ---------------------------------------------------------------------------


def rollout(run: str, worker: str) -> str:
    return f"{ROOT}/{TRAIN}/{check_name(run, 'run')}/rollout/{check_name(worker, 'worker')}"


def rollout_wildcard(run: str) -> str:
    """``aid/train/<run>/rollout/*``: what the trainer subscribes to."""
    return f"{ROOT}/{TRAIN}/{check_name(run, 'run')}/rollout/*"


def ack(run: str, worker: str) -> str:
    return f"{ROOT}/{TRAIN}/{check_name(run, 'run')}/ack/{check_name(worker, 'worker')}"


def policy(run: str) -> str:
    return f"{ROOT}/{TRAIN}/{check_name(run, 'run')}/policy"


# --- parsing ---------------------------------------------------------------------------------


def _parse_id(text: str, key: str) -> int:
    # Only the canonical spelling, so that parsing and formatting are inverses ("01" is bad).
    if not text.isdecimal() or not text.isascii() or str(int(text)) != text:
        raise ValueError(f"bad key {key!r}: id {text!r} is not a canonical integer >= 0")
    return int(text)


def parse_agent_key(key: str) -> tuple[str, int, str]:
    """``aid/<team>/agent/<id>/<kind>`` -> ``(team, id, kind)``; ValueError on anything else.

    ``key`` may be a zenoh KeyExpr: it is read through ``str()``.
    """
    key = str(key)
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "agent":
        raise ValueError(f"bad key {key!r}: expected {ROOT}/<team>/agent/<id>/<kind>")
    team, kind = parts[1], parts[4]
    try:
        check_team(team)
        _check_kind(kind)
    except ValueError as error:
        raise ValueError(f"bad key {key!r}: {error}") from None
    return team, _parse_id(parts[3], key), kind


def parse_alive_key(key: str) -> tuple[str, str, int]:
    """``aid/<team>/alive/<role>/<id>`` -> ``(team, role, id)``; ValueError on anything else."""
    key = str(key)
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "alive":
        raise ValueError(f"bad key {key!r}: expected {ROOT}/<team>/alive/<role>/<id>")
    team, role = parts[1], parts[3]
    try:
        check_team(team)
        check_name(role, "role")
    except ValueError as error:
        raise ValueError(f"bad key {key!r}: {error}") from None
    return team, role, _parse_id(parts[4], key)


def parse_measure_key(key: str, team: str) -> int:
    """``aid/<team>/world/measure/<id>`` (exactly: no wildcard) -> id; ValueError otherwise."""
    key = str(key)
    base = world_measure(team) + "/"
    if not key.startswith(base):
        raise ValueError(f"bad key {key!r}: expected {base}<id>")
    return _parse_id(key[len(base):], key)
