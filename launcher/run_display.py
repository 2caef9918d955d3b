"""What `aid run` shows while a team runs: the latest score and odometry, decoded only
when drawn (4 Hz), so that a flood cannot slow the router's process. A mixin of
launcher.run.Team.
"""

from __future__ import annotations

import time

import zenoh

import intent_proto as ip


class TeamDisplay:
    """The live progress table."""

    def _on_score(self, sample: zenoh.Sample) -> None:
        self.score_raw = sample.payload

    def _on_odom(self, sample: zenoh.Sample) -> None:
        try:
            agent = ip.keys.parse_agent_key(str(sample.key_expr))[1]
        except ValueError:
            return
        if agent < self.n:
            self.odom_raw[agent] = sample.payload

    def latest(self) -> tuple[float | None, dict[int, ip.Odom]]:
        """The latest score and odometry of this episode, for the display."""
        raw = self.score_raw
        score = None if raw is None else ip.safe_decode(raw, ip.Score, self.counters)
        odom = {}
        for i, raw in list(self.odom_raw.items()):
            msg = ip.safe_decode(raw, ip.Odom, self.counters)
            if msg is not None and msg.episode == self.episode and msg.agent == i:
                odom[i] = msg
        return (score.trace if score else None), odom

    def progress(self):
        from rich.table import Table

        elapsed = 0.0 if self.t_start is None else time.monotonic() - self.t_start
        trace, odom = self.latest()
        trace = "-" if trace is None else f"{trace:.3f}"
        table = Table(title=f"aid run  seed {self.cfg.seed}  team trace {trace}  "
                            f"{elapsed:.1f} s", title_justify="left")
        for col in ("agent", "planner", "distance", "remaining", "status"):
            table.add_column(col)
        for i in range(self.n):
            o = odom.get(i)
            status = ("dead" if self.alive.died("agent", i) else
                      "done" if o is not None and o.done else "running")
            table.add_row(str(i), self.cfg.planners[i],
                          "-" if o is None else f"{o.distance:.2f}",
                          "-" if o is None else f"{o.remaining:.2f}", status)
        return table
