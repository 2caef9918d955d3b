"""Who may start and stop a bus process's episode.

Control (`ControlGate`): an episode is started once and stopped only by a stop naming it;
a process spawned by the launcher knows its episode id from the command line and refuses
any other (`foreign_start`); otherwise `second_start` and `stray_stop`.
"""

from __future__ import annotations

from typing import Any

import intent_proto as ip


class ControlGate:
    """Who may start and stop the episode. `expected`: the episode id the launcher gave on
    our command line (None for a process started by hand: it takes the first start)."""

    def __init__(self, counters: ip.RejectCounter, expected: str | None = None):
        self.counters, self.expected = counters, expected
        self.control: ip.Control | None = None

    def _refusal(self, action: Any, episode: Any) -> str | None:
        if action == "start":
            if self.control is not None:
                return "second_start"
            if self.expected is not None and episode != self.expected:
                return "foreign_start"
            return None
        mine = self.control.episode if self.control is not None else self.expected
        return None if mine is not None and episode == mine else "stray_stop"

    def screen(self, body: dict) -> str | None:
        """A refusal reason from the raw body, before validation (None: validate it)."""
        return self._refusal(body.get("action"), body.get("episode"))

    def take(self, msg: ip.Control) -> str | None:
        """"start", "stop", or None when refused (counted as rejected.<reason>)."""
        reason = self._refusal(msg.action, msg.episode)
        if reason is not None:
            self.counters.reject(reason)
            return None
        return msg.action

    def latch(self, msg: ip.Control) -> None:
        self.control = msg
