"""A planner of your own: the spec `py:MODULE:CLASS` or `py:FILE.py:CLASS` (docs/PLANNERS.md).

MODULE is a dotted name Python can import (on PYTHONPATH); FILE.py a path, relative to the
working directory of the process that plans (an `aid run` hands its own to every agent).
CLASS is built with no arguments and must have what agent_node.core.planner.Planner has."""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from pathlib import Path

REQUIRED = ("needs_roadmap", "learned", "version", "reset", "plan", "warm_up")


def split_target(target: str) -> tuple[str, str]:
    """'examples/planners/lawnmower.py:Lawnmower' -> (the file or module, the class name)."""
    where, sep, cls = target.rpartition(":")
    if not sep or not where or not cls.isidentifier():
        raise ValueError(f"planner spec 'py:{target}' must be py:MODULE:CLASS or "
                         "py:FILE.py:CLASS")
    return where, cls


def load_class(target: str) -> type:
    """The planner class named by `target`, imported once a process; a clear ValueError if
    the file, module or class is not there or lacks a Planner's attributes."""
    where, name = split_target(target)
    if where.endswith(".py"):
        path = Path(where).resolve()
        if not path.is_file():
            raise ValueError(f"planner spec 'py:{target}': no file {where}")
        key = "aid_planner_" + re.sub(r"\W", "_", str(path))
        module = sys.modules.get(key)
        if module is None:
            spec = importlib.util.spec_from_file_location(key, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[key] = module  # dataclasses and pickling look modules up by name
            try:
                spec.loader.exec_module(module)
            except Exception as e:
                del sys.modules[key]
                raise ValueError(f"planner spec 'py:{target}': {where} failed to import: "
                                 f"{type(e).__name__}: {e}") from None
    else:
        try:
            module = importlib.import_module(where)
        except ImportError as e:
            raise ValueError(f"planner spec 'py:{target}': cannot import {where}: {e}") from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise ValueError(f"planner spec 'py:{target}': {where} has no class {name}")
    missing = [a for a in REQUIRED if not hasattr(cls, a)]
    if missing:
        raise ValueError(f"planner spec 'py:{target}': {name} lacks {', '.join(missing)} "
                         "(subclass agent_node.core.planner.BasePlanner)")
    return cls


def make(target: str):
    planner = load_class(target)()
    if not isinstance(getattr(planner, "name", None), str):
        raise ValueError(f"planner spec 'py:{target}': its planner has no `name` (a str)")
    return planner
