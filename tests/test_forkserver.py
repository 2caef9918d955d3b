"""The agents' fork server (agent_node/forkserver.py, supervise.serve_forks / ForkServer),
with real processes: a forked agent is `python -m agent_node` with its own log, title,
session and exit status; a bad request is answered and the server goes on; closing the
server stops the agents it forked; a learned planner loaded in the server is shared with
the agents, not loaded again. (A whole team forked this way plays the engine's episode
exactly: tests/test_bus.py, tests/test_order.py.)"""

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from belief_service.transport import bus, supervise

pytestmark = pytest.mark.slow


def wait_for(predicate, timeout=60.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.05)


def agent_args(port: int, i: int, planner: str = "greedy") -> list[str]:
    return ["--team", f"fork{port}", "--connect", bus.endpoint(port), "--parent",
            str(os.getpid()), "--id", str(i), "--planner", planner]


def memory_mb(pid: int) -> tuple[float, float]:
    """(resident, private) MiB: private pages are those no other process maps."""
    kb = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        k, v = line.split()[:2]
        kb[k.rstrip(":")] = int(v)
    return kb["Rss"] / 1024.0, (kb["Private_Clean"] + kb["Private_Dirty"]) / 1024.0


@pytest.fixture
def router():
    port = bus.free_port()
    session = bus.open_router(port)
    yield port, session
    session.close()


def test_a_forked_agent_runs_as_its_own_process(router, tmp_path):
    port, session = router
    forks = supervise.ForkServer("agent_node.forkserver", ["--planner", "greedy"],
                                 tmp_path / "server.log")
    try:
        agent = forks.spawn(agent_args(port, 0), tmp_path / "agent-0.log")
        alive = ip_alive(session, port, 0)
        wait_for(alive, what="liveliness token of the forked agent")
        assert agent.poll() is None and agent.pid != forks.proc.pid
        cmdline = Path(f"/proc/{agent.pid}/cmdline").read_bytes().replace(b"\0", b" ")
        assert b"-m agent_node --team" in cmdline and b"--id 0" in cmdline
        assert os.getpgid(agent.pid) == agent.pid  # its own group: killed as one
        with pytest.raises(subprocess.TimeoutExpired):
            agent.wait(timeout=0.2)
        os.kill(agent.pid, signal.SIGTERM)  # the agent's own stop handler: a clean exit
        assert agent.wait(timeout=20) == 0
        log = (tmp_path / "agent-0.log").read_text()
        assert "agent 0" in log and "forkserver" not in log, log  # its own log format

        usage = forks.spawn(["--id", "0", "--no-such-flag"], tmp_path / "usage.log")
        assert usage.wait(timeout=20) == 2  # argparse's exit status, as when spawned
        assert "--no-such-flag" in (tmp_path / "usage.log").read_text()

        killed = forks.spawn(agent_args(port, 2), tmp_path / "agent-2.log")
        wait_for(ip_alive(session, port, 2), what="agent 2's token")
        supervise.killpg(killed, signal.SIGKILL)
        assert killed.wait(timeout=20) == -signal.SIGKILL
    finally:
        forks.close()
    assert forks.proc.poll() is not None


def test_a_bad_request_is_answered_and_the_next_one_served(tmp_path):
    import json
    import sys

    server = subprocess.Popen([sys.executable, "-m", "agent_node.forkserver"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, env=supervise.child_env())
    try:
        log = tmp_path / "usage.log"
        usage = {"args": ["--id", "0", "--no-such-flag"], "log": str(log)}
        for line in (b"not json", b'{"log": "x"}', json.dumps(usage).encode()):
            server.stdin.write(line + b"\n")
        server.stdin.flush()
        replies = [json.loads(server.stdout.readline()) for _ in range(4)]
        assert "bad request" in replies[0]["error"] and "bad request" in replies[1]["error"]
        pid = replies[2]["pid"]
        assert replies[3] == {"exit": pid, "rc": 2}  # argparse's status, as when spawned
        assert "--no-such-flag" in log.read_text()
    finally:
        server.kill()
        server.wait()


def test_closing_the_server_stops_its_agents(router, tmp_path):
    """The server exits when its stdin closes (the launcher is done, or dead); an agent it
    forked then sees its parent change and stops on its own."""
    port, session = router
    forks = supervise.ForkServer("agent_node.forkserver", [], tmp_path / "server.log")
    agent = forks.spawn(agent_args(port, 0), tmp_path / "agent-0.log")
    wait_for(ip_alive(session, port, 0), what="the agent's token")
    forks.proc.stdin.close()
    assert forks.proc.wait(timeout=10) == 0
    assert agent.wait(timeout=20) == supervise.ForkServer.FORK_SERVER_GONE
    assert not Path(f"/proc/{agent.pid}").exists()


def test_a_learned_planner_is_loaded_once_in_the_server(router, tmp_path):
    """`aid`'s torch, checkpoint and traced networks are in the server's memory: the agent
    forked from it builds the same planner without copying them (its private memory a
    fraction of the server's), and an agent forked from a server that preloaded nothing
    pays them itself."""
    port, session = router
    warm = supervise.ForkServer("agent_node.forkserver", ["--planner", "aid"],
                                tmp_path / "warm.log")
    cold = supervise.ForkServer("agent_node.forkserver", [], tmp_path / "cold.log")
    try:
        a = warm.spawn(agent_args(port, 0, "aid"), tmp_path / "agent-0.log")
        b = cold.spawn(agent_args(port, 1, "aid"), tmp_path / "agent-1.log")
        wait_for(ip_alive(session, port, 0), timeout=120, what="the warm agent's token")
        wait_for(ip_alive(session, port, 1), timeout=120, what="the cold agent's token")
        (resident, _), (_, shared), (_, alone) = (memory_mb(p) for p in
                                                  (warm.proc.pid, a.pid, b.pid))
        assert resident > 250, resident  # torch, the checkpoint and the traces
        assert shared < alone / 3, (shared, alone)
    finally:
        for f in (warm, cold):
            for c in f.children.values():
                supervise.killpg(c, signal.SIGKILL)
            f.close()


def ip_alive(session, port: int, agent: int):
    import intent_proto as ip

    key = ip.keys.alive(f"fork{port}", "agent", agent)

    def present() -> bool:
        return any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0))
    return present
