"""`aid swap`: ask one agent to take another checkpoint during a run."""

from __future__ import annotations

import intent_proto as ip
from belief_service.transport import bus


def request_swap(connect: str, team: str, agent: int, checkpoint: str,
                 timeout: float = 30.0, credentials=None) -> ip.SwapReply | None:
    """Send the request to the agent's swap queryable; None if no agent answered (or the
    router refused the query: only the run's operator credential may swap)."""
    from launcher.latest_run import credential

    session = bus.open_client(connect, credential(connect, team, "operator", credentials))
    try:
        payload = ip.encode(ip.SwapRequest(checkpoint=checkpoint))
        for reply in session.get(ip.keys.swap(team, agent), payload=payload, timeout=timeout):
            if reply.ok is not None:
                msg = ip.decode(reply.ok.payload.to_bytes(), ip.SwapReply)
                return msg
        return None
    finally:
        session.close()
