"""Two machines in one: two network namespaces made here, joined by a veth pair
with link-local addresses that exist only inside them, a router in each joined over mutual
TLS with the run's CA. Host A runs `aid run` (its router, the world, the monitor, agents
0-1), host B a standalone router and agents 2-3 started by hand, as docs/BUS.md's recipe.

- lockstep: the final trace equals `aid bench` exactly;
- a 3 s partition (the veth link down, then up) during a free-running run: the team still
  finishes, and the record says what host A saw of host B.

Skipped, saying why, where namespaces cannot be made (no root, no `ip`). The namespaces
are removed whatever happens.
"""

from __future__ import annotations

import pytest
from test_bus import engine_record

from belief_service.transport import auth
from launcher.benches.netns import ADDR, TEAM, Hosts, NetnsError, two_host_run

pytestmark = pytest.mark.slow


@pytest.fixture
def hosts():
    h = Hosts()
    try:
        h.make()
    except NetnsError as e:
        pytest.skip(str(e))
    try:
        yield h
    finally:
        h.cleanup()


def test_lockstep_across_two_hosts_over_tls_equals_the_bench(hosts, tmp_path):
    sec = auth.make(tmp_path / "sec", TEAM, 4, hosts=list(ADDR.values()))
    rc, rec, log = two_host_run(hosts, sec, tmp_path / "lockstep", "--lockstep", "--seed", "3",
                                "--budget", "0.6")
    assert rc == 0, log[-3000:]
    engine = engine_record(3, 4, 0.6)
    assert rec["final_trace"] == engine["final_trace"]
    assert rec["trace_curve"] == engine["trace_curve"]
    assert rec["complete"] and rec["outcome"] == []


def test_a_partition_between_the_hosts_during_a_free_running_run(hosts, tmp_path):
    sec = auth.make(tmp_path / "sec", TEAM, 4, hosts=list(ADDR.values()))
    rc, rec, log = two_host_run(hosts, sec, tmp_path / "partition", "--seed", "5",
                                "--budget", "3.0", partition_s=3.0)
    assert rec, log[-3000:]
    # The team finished: every agent, on either side, spent its budget.
    assert rec["distances"] == pytest.approx([3.0] * 4), (rec["outcome"], log[-2000:])
    assert rec["dead_agents"] == [] and rec["hung_agents"] == []
    # What host A saw: agents 2-3 silent for the partition (or, had their odometry come
    # back within HANG_S, decisions taken without their plans), and then back.
    silent = {a for a, _, s in rec["silences"] if s >= 2.5}
    missed = {j for d in rec["decisions"] for j in d.get("order_missed") or []}
    assert silent == {2, 3} or missed & {0, 1, 2, 3}, (rec["silences"], missed)
    assert rc == 0 and rec["complete"], rec["outcome"]
