"""Hostile traffic against a real team: real processes, loopback zenoh, free ports.

The attacker is another client of the launcher's router (launcher/benches/hostile.py): on an
--insecure bus, where it may say anything anywhere (under the default access control most
of it never reaches the team, tests/test_security.py), and as an insider on the default
bus: agent 0's own process and session (launcher/benches/insider.py), whose credential
puts from no other session. Every case is here: floods of another episode, forged
sequence numbers, oversize payloads, stray control, an insider's 20 s flood, forged
measurements, a second launch on a live team, a killed launcher.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from procs import children_of
from test_bus import ROOT, aid_run, engine_record, finish, record_of, when_moved

from belief_service.transport import bus
from launcher.benches.hostile import COUNTER, FORGERIES, INSIDER, attacked_run

pytestmark = pytest.mark.slow


def test_soak_20000_hostile_messages_during_a_lockstep_run(tmp_path):
    """Wrong episodes, forged seqs, oversize payloads and stray control, flat out, from
    the first move on: the episode is still exactly the bench's; the router's per-link
    rate limit drops most of the flood, and what passes it is counted, by reason, at
    every agent that hears it."""
    r = attacked_run(tmp_path / "run", seed=0, messages=20_000, team="soak")
    assert r["exit_code"] == 0, r.get("error") or r["record"]["outcome"]
    assert r["sent"] == 20_000
    rec = r["record"]
    engine = engine_record(0, 3, 3.0)
    assert rec["final_trace"] == engine["final_trace"]  # 64.398..., exactly
    assert rec["trace_curve"] == engine["trace_curve"]
    assert rec["complete"] and rec["outcome"] == []
    for j in range(3):
        got, most = r["stats"][str(j)], r["expected"][j]
        # Each message that passed the router ends in its own reason (no more than sent).
        counted = {name: got.get(name, 0) for name in most}
        assert all(counted[n] <= most[n] for n in most), (j, counted, most)
        assert sum(n > 0 for n in counted.values()) >= 3, (j, counted)  # which pass: timing
        assert got.get("gaps", 0) == 0  # (a batch asked for again may arrive twice)
        assert got["decisions"] == 15
    assert sum(name in rec["monitor_counters"] for name in set(COUNTER.values())) >= 3


PEERS = ("agent-1", "agent-2", "monitor")  # agent 0 is the insider


def peaks(r) -> dict[str, float]:
    return {**r["summary"]["peak_memory_mb"], "monitor": r["record"]["monitor_peak_mb"]}


def test_an_insiders_20s_flood_leaves_the_run_exact_on_time_and_small(tmp_path):
    """Agent 0 itself on the default secured bus, from its own process and session:
    20 s of another episode's intents, intents with seq ahead, ~60 KB, ~70 KB and ~100 KB
    envelopes, bytes that are not msgpack and a raw seq of 2^64-1 on agent 0's keys, 20,000
    a second from its first move (about a core of this 2-core machine in all: the insider's
    own process, the router's dropping, the peers' reading: docs/SECURITY.md). The episode
    completes, exactly the bench's, in a small multiple of the undisturbed episode's time
    (the slower of one run before and one after: on a shared machine an undisturbed
    episode's own time varies by a third), and no peer grows more than 50 MB over it. The
    flood shares agent 0's process (and its GIL) with agent 0's planner, and a lockstep
    team waits for agent 0: an insider may always slow its own turn (docs/SECURITY.md)."""
    calm = attacked_run(tmp_path / "calm", messages=0, insider=True, team="calm")
    r = attacked_run(tmp_path / "flood", messages=0, insider=True, seconds=20.0,
                     rate=20_000, attacks=INSIDER, team="flood")
    again = attacked_run(tmp_path / "again", messages=0, insider=True, team="again")
    assert calm["exit_code"] == 0 and r["exit_code"] == 0, r.get("error")
    undisturbed = max(calm["record"]["wall_time_s"], again["record"]["wall_time_s"])
    engine = engine_record(0, 3, 3.0)
    rec = r["record"]
    assert rec["complete"] and rec["outcome"] == []
    assert rec["final_trace"] == engine["final_trace"]
    assert rec["trace_curve"] == engine["trace_curve"]
    assert r["flood_s"] >= 19 and r["sent"] > 200_000
    # Agent 0's real batches lose to the flood at its own link's limit; each peer asks for
    # its next one as it starts to wait, and agent 0's history answers as it is sent
    # (bus.ask_ahead), so a loss costs no stall: 1.33x, 1.37x, 2.49x (another job came up
    # between the third pair's two runs) and 0.84x at a lower load, where a stall of 0.2-1 s
    # a loss made it 1.2-2.6x (docs/SECURITY.md). The aim is 2x, not held on this shared
    # machine under load, so the bound is 3x (it was 6x); before, the run hung.
    assert rec["wall_time_s"] <= 3 * undisturbed, (rec["wall_time_s"], undisturbed)
    grown = {p: peaks(r)[p] - peaks(calm)[p] for p in PEERS}
    assert all(mb <= 50 for mb in grown.values()), grown
    for j in ("1", "2"):
        got = r["stats"][j]
        # The raw batches got past the router's limits and were refused at the door; the
        # rest was on agent 0's intent key, where an agent may not put (its batch carries
        # its intent): the router dropped it all.
        assert got.get("rejected.seq_ahead", 0) > 0, (j, got)
        assert got.get("ignored.other_episode", 0) == got.get("rejected.not_msgpack", 0) == 0
        assert got.get("gaps", 0) == 0 and got["decisions"] == 15
    # A batch lost while its successor arrived was asked for again, not skipped (it once
    # left this record at 86 of 90 measurements, still saying complete).
    assert rec["monitor_counters"].get("gaps", 0) == 0 and len(rec["measurements"]) == 90
    assert all(r["stats"][j].get("asked.ahead", 0) > 0 for j in ("1", "2")), r["stats"]
    assert r["stats"]["0"].get("parked.measurements", 0) > 0, r["stats"]["0"]


def test_an_insiders_second_sessions_put_nothing(tmp_path):
    """Agent 0 floods 6,000 batches (another episode's, and raw ones of seq 2^64-1) a
    second for 5 s from its first move, in turn from its own session and 15 more of its
    credential (session ids of their own: a session with agent 0's id is refused while
    agent 0 is connected). The router lets the credential put only from agent 0's id, so
    what a hearer refuses is no more than agent 0's own session sent (before, it passed
    the router 16 times one link's allowance); nothing is dropped unread and the run is
    exactly the bench's."""
    r = attacked_run(tmp_path / "run", messages=0, insider=True, seconds=5.0, rate=6000,
                     attacks=("episode_batch", "seq_raw"), team="sessions", sessions=16)
    assert r["exit_code"] == 0, r.get("error")
    assert r["refused"] is True
    rec = r["record"]
    engine = engine_record(0, 3, 3.0)
    assert rec["complete"] and rec["final_trace"] == engine["final_trace"]
    assert rec["trace_curve"] == engine["trace_curve"]
    assert r["flood_s"] >= 4.5 and r["sent"] > 20_000
    for counts in (r["stats"]["1"], r["stats"]["2"], rec["monitor_counters"]):
        got = counts.get("ignored.other_episode", 0) + counts.get("rejected.seq_ahead", 0)
        assert 0 < got <= r["sent_own"], (got, r["sent_own"], r["sent"], counts)
        assert not any(k.startswith(("dropped.", "limited.")) for k in counts), counts
        assert counts.get("gaps", 0) == 0


def test_a_forged_batch_is_fused_by_no_one(tmp_path):
    """Agent 0's process sends, after each of its real batches, the next one first,
    lying in turn: a made-up value at a point agent 0 never visited with a real receipt
    of other values; no points and the budget claimed spent (it would be done
    everywhere); the batch just sent, receipt and all, again. Every peer and the monitor
    refuse each, for its reason, and the record is exactly the bench's (once the first
    was fused everywhere: trace 64.4 -> 48.2)."""
    r = attacked_run(tmp_path / "run", messages=0, insider=True, forge=True, team="forge")
    assert r["exit_code"] == 0, r.get("error")
    assert r["forged"] >= 10 and set(r["forged_by"]) == set(FORGERIES)
    rec = r["record"]
    engine = engine_record(0, 3, 3.0)
    assert rec["final_trace"] == engine["final_trace"]
    assert rec["trace_curve"] == engine["trace_curve"]
    assert [0, 0.5, 0.5, 10.0] not in rec["measurements"]
    for counts in (r["stats"]["1"], r["stats"]["2"], rec["monitor_counters"]):
        for kind, reason in FORGERIES.items():  # the last may come after agent 0 is done
            assert counts.get(f"rejected.{reason}", 0) >= r["forged_by"][kind] - 1, counts


def test_killed_launcher_leaves_an_incomplete_record(tmp_path):
    """The launcher hosts the router: killing it must not leave a record that says the
    episode completed."""
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "1", "--budget", "30")
    mover = when_moved(port, f"t{port}", 1, lambda: os.kill(proc.pid, signal.SIGKILL),
                       credentials=out / "security" / "spy.json")
    mover.join(timeout=90)
    proc.wait(timeout=30)
    deadline = time.monotonic() + 30
    while children_of(proc.pid) and time.monotonic() < deadline:  # they notice and exit
        time.sleep(0.1)
    assert children_of(proc.pid) == {}
    rec = record_of(out)
    assert not rec["complete"] and rec["outcome"], rec["outcome"]


def test_second_launch_on_a_live_team_is_refused(tmp_path):
    """A second `aid run` with a team name that is live on the router is refused before
    it starts anything, naming --team; the first run is untouched (exactly the engine)."""
    proc, port, out = aid_run(tmp_path, "--agents", "3", "--seed", "2", "--lockstep",
                              "--budget", "0.6", "--spawn-agents", "0-1")
    team = f"t{port}"
    try:
        deadline = time.monotonic() + 60
        while not (out / "logs" / "agent-1.log").exists():  # the first launch has spawned
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        second = subprocess.run(
            [sys.executable, "-m", "launcher.cli", "run", "--connect", bus.endpoint(port),
             "--team", team, "--budget", "0.6", "--out", str(tmp_path / "second"),
             "--security", str(out / "security")],  # the router's users: it may log in
            cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        assert "--team" in second.stderr and len(second.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "second" / "logs").exists()  # nothing was spawned
        hand = subprocess.Popen([sys.executable, "-m", "agent_node", "--id", "2", "--team",
                                 team, "--connect", bus.endpoint(port), "--credentials",
                                 str(out / "security" / "agent-2.json")], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rc, _, err = finish(proc, timeout=120)
        assert rc == 0, err
        assert hand.wait(timeout=30) == 0
    finally:
        proc.kill()
    assert record_of(out)["final_trace"] == engine_record(2, 3, 0.6)["final_trace"]
