"""The multi-host figures of docs/BENCHMARKS.md, on two network namespaces
(launcher/benches/netns.py: root, iproute2):

    python -m launcher.benches.hostbench --out runs/hostbench [--seeds 0-2] [--pings 300]

- lockstep across the hosts, over mutual TLS and over plain TCP (--insecure), against the
  in-process engine: exactness and episode time (`wall_time_s` of the record);
- message latency between the hosts: round trips of a 1 KB put, agent 0 on host a to agent
  2 on host b and back, through both routers, TLS against TCP (one clock: no skew);
- a 3 s partition during a free-running run against the same run undisturbed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from launcher.benches.netns import ADDR, TEAM, TLS_PORT, Hosts, NetnsError, two_host_run


def session(connect: str, credentials: str | None):
    """A client of the router on this host, once it listens (it starts beside us)."""
    from belief_service.transport import bus

    deadline = time.monotonic() + 60
    while True:
        try:
            return bus.open_client(connect, credentials)
        except bus.BusError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def pong(connect: str, credentials: str | None, team: str) -> int:
    """Echo agent 0's intent key on agent 2's, until killed."""
    import threading

    import intent_proto as ip
    from belief_service.transport import bus

    s = session(connect, credentials)
    pub = s.declare_publisher(ip.keys.intent(team, 2), congestion_control=bus.BLOCK)
    sub = s.declare_subscriber(ip.keys.intent(team, 0), lambda x: pub.put(bus.payload_bytes(x)))
    print("pong ready", flush=True)
    threading.Event().wait()
    sub.undeclare()
    return 0


def ping(connect: str, credentials: str | None, team: str, n: int) -> dict:
    import queue

    import intent_proto as ip
    from belief_service.transport import bus

    s = session(connect, credentials)
    back: queue.Queue = queue.Queue()
    sub = s.declare_subscriber(ip.keys.intent(team, 2), lambda x: back.put(time.perf_counter()))
    pub = s.declare_publisher(ip.keys.intent(team, 0), congestion_control=bus.BLOCK)
    deadline = time.monotonic() + 60
    while True:  # until the echo path stands (subscriptions reach both routers)
        pub.put(b"probe")
        try:
            back.get(timeout=0.2)
            break
        except queue.Empty:
            if time.monotonic() > deadline:
                raise SystemExit("no echo from host b within 60 s") from None
    time.sleep(0.5)
    while not back.empty():
        back.get()
    payload = bytes(1024)
    rtts = []
    for _ in range(n):
        t0 = time.perf_counter()
        pub.put(payload)
        rtts.append((back.get(timeout=10) - t0) * 1e3)
    sub.undeclare()
    s.close()
    rtts.sort()
    return {"pings": n, "rtt_ms_median": round(statistics.median(rtts), 3),
            "rtt_ms_p90": round(rtts[int(0.9 * n)], 3), "rtt_ms_p99": round(rtts[int(0.99 * n)], 3)}


def latency(hosts: Hosts, sec: Path, out: Path, tls: bool, n: int) -> dict:
    """Both routers by hand, the pong on host b, the ping on host a."""
    out.mkdir(parents=True)
    link = f"{'tls' if tls else 'tcp'}/{ADDR['a']}:{TLS_PORT}"
    secure = ["--security", str(sec)] if tls else ["--insecure"]
    cred = (lambda i: ["--credentials", str(sec / f"agent-{i}.json")]) if tls else (lambda i: [])
    started = [
        hosts.start("a", "-m", "belief_service.transport.bus", *secure, "--listen",
                    "tcp/127.0.0.1:7447", "--listen", link, log=out / "router-a.log"),
        hosts.start("b", "-m", "belief_service.transport.bus", *secure, "--listen",
                    "tcp/127.0.0.1:7447", "--connect", link, log=out / "router-b.log"),
        hosts.start("b", "-m", "launcher.benches.hostbench", "pong", "--team", TEAM, *cred(2),
                    log=out / "pong.log")]
    try:
        p = hosts.start("a", "-m", "launcher.benches.hostbench", "ping", "--team", TEAM, "--pings",
                        str(n), *cred(0), log=out / "ping.log")
        p.wait(timeout=300)
        return json.loads((out / "ping.log").read_text().strip().splitlines()[-1])
    finally:
        for q in started:
            q.terminate()
            q.wait(timeout=30)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m launcher.benches.hostbench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", nargs="?", default="bench", choices=("bench", "ping", "pong"))
    ap.add_argument("--out", type=Path, default=Path("runs/hostbench"))
    ap.add_argument("--seeds", default="0-2", help="lockstep seeds (4 agents, budget 3)")
    ap.add_argument("--pings", type=int, default=300)
    ap.add_argument("--team", default=TEAM)
    ap.add_argument("--credentials", default=None)
    args = ap.parse_args(argv)
    connect = "tcp/127.0.0.1:7447"
    if args.mode == "pong":
        return pong(connect, args.credentials, args.team)
    if args.mode == "ping":
        print(json.dumps(ping(connect, args.credentials, args.team, args.pings)), flush=True)
        return 0

    from belief_service.core.scenario import parse_seeds
    from belief_service.transport import auth
    from launcher.benches.bench import run_one

    hosts = Hosts()
    try:
        hosts.make()
    except NetnsError as e:
        print(f"hostbench: {e}", file=sys.stderr)
        return 2
    result: dict = {"command": sys.argv, "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                               time.gmtime())}
    try:
        sec = auth.make(args.out / "sec", TEAM, 4, hosts=list(ADDR.values()))
        for tls in (True, False):
            name = "tls" if tls else "insecure"
            result[f"latency_{name}"] = latency(hosts, sec, args.out / f"ping-{name}", tls,
                                                args.pings)
            print(name, result[f"latency_{name}"], flush=True)
        rows = []
        for seed in parse_seeds(args.seeds):
            engine = run_one("rigtree", 4, seed, {"budget": 3.0})
            for tls in (True, False):
                name = "tls" if tls else "insecure"
                rc, rec, _ = two_host_run(hosts, sec, args.out / f"lockstep-{name}-s{seed}",
                                          "--lockstep", "--seed", str(seed), "--budget", "3.0",
                                          tls=tls)
                rows.append({"seed": seed, "mode": name, "exit": rc,
                             "final_trace": rec.get("final_trace"),
                             "bench_trace": engine["final_trace"],
                             "exact": rec.get("final_trace") == engine["final_trace"],
                             "wall_time_s": round(rec.get("wall_time_s", float("nan")), 3)})
                print(rows[-1], flush=True)
        result["lockstep"] = rows
        part = []
        for partition in (0.0, 3.0):
            rc, rec, _ = two_host_run(hosts, sec, args.out / f"free-p{partition:g}", "--seed",
                                      "5", "--budget", "3.0", partition_s=partition)
            part.append({"partition_s": partition, "exit": rc, "complete": rec.get("complete"),
                         "final_trace": rec.get("final_trace"),
                         "wall_time_s": round(rec.get("wall_time_s", float("nan")), 3),
                         "distances": rec.get("distances"), "silences": rec.get("silences"),
                         "order_missed": sum(len(d.get("order_missed") or [])
                                             for d in rec.get("decisions", []))})
            print(part[-1], flush=True)
        result["partition"] = part
    finally:
        hosts.cleanup()
    (args.out / "hostbench.json").write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out / 'hostbench.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
