"""Swapping a running agent's checkpoint (`aid swap`): a mixin of AgentNode
(agent_node/node.py), whose planner, lock and counters it uses."""

from __future__ import annotations

import logging
from typing import cast

import zenoh

import intent_proto as ip
from agent_node.core.planner import LearnedPlanner

log = logging.getLogger("agent")


class Swapping:
    """The swap queryable's answer (AgentNode declares it)."""

    def _on_swap(self, query: zenoh.Query) -> None:
        """Validate a checkpoint and take it for the next decision, or refuse and keep the
        old one. Never raises: a bad request is an answer, not a crash."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        req = ip.safe_decode(payload, ip.SwapRequest, self.counters)
        if req is None:
            reply = ip.SwapReply(ok=False, version=self.version(), reason="malformed request")
        else:
            reply = self._swap(req.checkpoint)
        self.counters.count("swaps.ok" if reply.ok else "swaps.refused")
        log.info("swap to %s: %s", req.checkpoint if req else "?", reply.reason or reply.version)
        query.reply(ip.keys.swap(self.team, self.id), ip.encode(reply))

    def version(self) -> str:
        return self.planner.version

    def _swap(self, checkpoint: str) -> ip.SwapReply:
        if not self.planner.learned:
            return ip.SwapReply(ok=False, version=self.version(),
                                reason=f"planner {self.spec!r} takes no checkpoint")
        from agent_node.policy.checkpoint import CheckpointError, load_checkpoint

        try:
            # a planner with its own checkpoint format loads it itself (intentmaipp)
            policy = getattr(self.planner, "load_policy", load_checkpoint)(checkpoint)
        except CheckpointError as e:
            return ip.SwapReply(ok=False, version=self.version(), reason=str(e)[:1000])
        except Exception as e:  # anything else a broken file can raise: refuse, keep going
            return ip.SwapReply(ok=False, version=self.version(),
                                reason=f"{type(e).__name__}: {e}"[:1000])
        with self.cv:  # the planner reads its policy once per decision
            try:
                cast(LearnedPlanner, self.planner).swap(policy)
            except Exception as e:  # a checkpoint this planner cannot take: refuse
                return ip.SwapReply(ok=False, version=self.version(),
                                    reason=f"planner refused it: {type(e).__name__}: {e}"[:1000])
        return ip.SwapReply(ok=True, version=policy.version)
