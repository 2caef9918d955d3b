"""Identities and access control on the bus.

Every process of a run has its own identity: a zenoh user with a random password, written
to a credential file only its owner may read (mode 0600, never on a command line). The
router holds the dictionary of every user and an access-control policy whose default is
deny, so a process can publish only on its own keys:

    agent i     puts on aid/<team>/agent/i/**, its token, its stats/swap queryables;
                hears the team; asks the world for measurements (all of it only from
                its own session id, written in its credential: a second session of the
                credential is refused, or with another id may hear but never put)
    world       answers aid/<team>/world/measure/<i> (only agent i may ask there)
    monitor     puts aid/<team>/score;  recorder: hears, its token
    launcher    the only one that puts aid/<team>/control
    spy         hears aid/** and reads the agents' stats: read-only
    operator    what the spy may, plus the agents' swap queryables (`aid swap`)
    replay      puts only on aid/<team>-replay/** (`aid replay`: never on the live team)
    router      another machine's router (everything on the team's keys, over TLS)
    worker w    puts only aid/train/<run>/rollout/<w>; hears policy and ack/<w>
    trainer     puts policy and ack/*, hears rollout/*

A security directory holds all of it (made by `aid run` per run, or by hand for several
machines: `python -m belief_service.transport.auth DIR --team T --agents 4 --host 10.0.0.1`):

    users.txt        the router's dictionary (user:password lines), 0600
    <user>.json      one credential a process, 0600
    acl.json         the policy (no secret); security.json what it was made for
    tls/             the run CA and one router certificate (only with --host):
                     ca.pem, router.pem, router.key (0600); the CA key is not kept

The router enforces the policy per link: a forged message is dropped at the router and
reaches no one. Between machines the routers trust each other (user `router`, over mutual
TLS with the run CA) and each enforces the policy on its own clients.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from belief_service.transport.tls import ROUTER_CN, make_tls
from belief_service.transport.tls import write_secret as _write_secret
from intent_proto import keys

USERS = "users.txt"
ACL = "acl.json"
META = "security.json"
TLS = "tls"
TEAM_ROLES = ("launcher", "world", "monitor", "recorder", "spy", "operator", "router",
              "replay")
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


class AuthError(ValueError):
    """A credential or security directory that cannot be used (the message says why)."""


def agent_user(i: int) -> str:
    return f"agent-{keys.check_id(i)}"


def replay_team(team: str) -> str:
    """The team name `aid replay` publishes a recording on (its user may put only there)."""
    return keys.check_team(f"{keys.check_team(team)}-replay")


def worker_user(slot: int) -> str:
    return f"worker-{keys.check_id(slot, 'worker slot')}"


# Slots beyond the spawned workers, for workers started by hand on other machines.
HAND_SLOTS = 8


def worker_name(slot: int) -> str:
    """A new worker name of a slot (w<slot>-<random>): the slot's user may put only on
    names of its slot, and every process gets a fresh one (a name's sequence numbers are
    its own)."""
    return f"w{keys.check_id(slot, 'worker slot')}-{secrets.token_hex(4)}"


# --- the policy ------------------------------------------------------------------------------


class _Policy:
    def __init__(self):
        self.rules: list[dict] = []
        self.subjects: list[dict] = []
        self.policies: list[dict] = []

    def allow(self, users: list[str], rule_id: str, messages: list[str], flows: list[str],
              key_exprs: list[str], cert_names: list[str] | None = None,
              zids: list[str] | None = None) -> None:
        self.rules.append({"id": rule_id, "permission": "allow", "messages": messages,
                           "flows": flows, "key_exprs": key_exprs})
        who = {"cert_common_names": cert_names} if cert_names else {"usernames": users}
        if zids:  # and only from these session ids
            who["zids"] = zids
        self.subjects.append({"id": f"{rule_id}.who", **who})
        self.policies.append({"id": f"{rule_id}.policy", "rules": [rule_id],
                              "subjects": [f"{rule_id}.who"]})

    def config(self) -> dict:
        return {"enabled": True, "default_permission": "deny", "rules": self.rules,
                "subjects": self.subjects, "policies": self.policies}


def _hear(p: _Policy, users: list[str], prefix: str, name: str) -> None:
    """Subscribe under prefix/** and see what is published and declared there (a
    publisher's router tells it which subscribers exist: deny that and it sends nothing)."""
    p.allow(users, f"{name}.in", ["declare_subscriber", "declare_liveliness_subscriber",
                                  "liveliness_query"], ["ingress"], [f"{prefix}/**"])
    p.allow(users, f"{name}.out", ["put", "declare_subscriber", "declare_queryable",
                                   "liveliness_token", "reply"], ["egress"], [f"{prefix}/**"])


def _serve(p: _Policy, users: list[str], name: str, own: list[str],
           asked: list[str] | None = None, zids: list[str] | None = None) -> None:
    """Declare a queryable on `own` keys and answer there; be asked there, or by the
    wildcard queries `asked` that include them (a query keeps its key expression on the
    way to each queryable; who may ask at all is the askers' ingress rule)."""
    p.allow(users, f"{name}.decl", ["declare_queryable", "reply"], ["ingress"], own, zids=zids)
    p.allow(users, f"{name}.asked", ["query"], ["egress"], asked or own)


def _ask(p: _Policy, users: list[str], name: str, key_exprs: list[str],
         zids: list[str] | None = None) -> None:
    p.allow(users, f"{name}.ask", ["query"], ["ingress"], key_exprs, zids=zids)
    p.allow(users, f"{name}.answer", ["reply"], ["egress"], key_exprs)


def new_zid() -> str:
    """A random zenoh session id (hex, no leading zero)."""
    return f"{secrets.randbits(63) | 1 << 63:x}"


def team_policy(p: _Policy, team: str, agents: int, zids: list[str]) -> None:
    """`zids[i]`: agent i's session id; its puts, token, queryables, measurement queries
    and history asks are allowed from that session only (hearing from any)."""
    t = f"{keys.ROOT}/{keys.check_team(team)}"
    members = ["launcher", "world", "monitor", "recorder"] + [agent_user(i)
                                                              for i in range(agents)]
    _hear(p, members, t, "team.hear")
    _hear(p, ["spy", "operator"], keys.ROOT, "spy.hear")
    _ask(p, ["launcher", "spy", "operator"], "stats", [f"{t}/agent/*/stats"])
    _ask(p, ["operator"], "swap", [f"{t}/agent/*/swap"])
    for i in range(agents):
        a, base, z = agent_user(i), f"{t}/agent/{i}", [zids[i]]
        # Its batch carries its decision's intent, so it puts nothing on its intent key
        # (an intent alone is a history answer, a reply): a put there is an insider's,
        # dropped at the router before anyone pays for it.
        p.allow([a], f"{a}.say", ["put"], ["ingress"], [f"{base}/odom", f"{base}/measurements"],
                zids=z)
        p.allow([a], f"{a}.token", ["liveliness_token"], ["ingress"], [f"{t}/alive/agent/{i}"],
                zids=z)
        _serve(p, [a], f"{a}.serve", [f"{base}/stats", f"{base}/swap", f"{base}/history"],
               [f"{t}/agent/*/stats", f"{t}/agent/*/swap", f"{t}/agent/*/history"], zids=z)
    # A peer or the monitor asks an agent again for a batch or intent it missed; a peer
    # from its own session only, so the router's per-link query limit (bus.QUERY_HZ) is
    # one credential's too.
    _ask(p, ["monitor"], "history", [f"{t}/agent/*/history"])
    for i in range(agents):  # and the world on its own key: the world knows who asks
        _ask(p, [agent_user(i)], f"history.{i}", [f"{t}/agent/*/history"], [zids[i]])
        _ask(p, [agent_user(i)], f"measure.{i}", [f"{t}/world/measure/{i}"], [zids[i]])
    _serve(p, ["world"], "world.serve", [f"{t}/world/measure/*"])
    p.allow(["world"], "world.token", ["liveliness_token"], ["ingress"], [f"{t}/alive/world/0"])
    p.allow(["monitor"], "monitor.say", ["put"], ["ingress"], [f"{t}/score"])
    p.allow(["monitor"], "monitor.token", ["liveliness_token"], ["ingress"],
            [f"{t}/alive/monitor/0"])
    p.allow(["recorder"], "recorder.token", ["liveliness_token"], ["ingress"],
            [f"{t}/alive/recorder/*"])
    p.allow(["launcher"], "launcher.say", ["put"], ["ingress"], [f"{t}/control"])
    replayed = f"{keys.ROOT}/{replay_team(team)}/**"
    p.allow(["replay"], "replay.say", ["put"], ["ingress"], [replayed])
    # It learns of the subscribers that may hear it (the spy's are on aid/**): a publisher
    # that knows of none sends nothing.
    p.allow(["replay"], "replay.see", ["declare_subscriber"], ["egress"],
            [replayed, f"{keys.ROOT}/**"])
    p.allow(["launcher"], "launcher.token", ["liveliness_token"], ["ingress"],
            [f"{t}/alive/launcher/*"])
    # Another machine's router carries its own clients' traffic (it checks them itself).
    # Known by its certificate: a router that accepted the link learns no user name of the
    # one that opened it, and both sides must know whom they talk to.
    p.allow([], "router.all", ALL_MESSAGES, ["ingress", "egress"], [f"{t}/**"],
            cert_names=[ROUTER_CN])


def training_policy(p: _Policy, run: str, workers: int) -> None:
    r = f"{keys.ROOT}/{keys.TRAIN}/{keys.check_name(run, 'run')}"
    for s in range(workers):
        w = worker_user(s)
        p.allow([w], f"{w}.say", ["put"], ["ingress"], [f"{r}/rollout/w{s}-$*"])
        p.allow([w], f"{w}.in", ["declare_subscriber"], ["ingress"],
                [f"{r}/policy", f"{r}/ack/w{s}-$*"])
        p.allow([w], f"{w}.out", ["put"], ["egress"], [f"{r}/policy", f"{r}/ack/w{s}-$*"])
        p.allow([w], f"{w}.see", ["declare_subscriber", "declare_queryable"], ["egress"],
                [f"{r}/**"])
    p.allow(["trainer"], "trainer.say", ["put"], ["ingress"], [f"{r}/policy", f"{r}/ack/*"])
    p.allow(["trainer"], "trainer.in", ["declare_subscriber"], ["ingress"], [f"{r}/rollout/*"])
    p.allow(["trainer"], "trainer.out", ["put", "declare_subscriber", "declare_queryable"],
            ["egress"], [f"{r}/**"])


# --- files -----------------------------------------------------------------------------------


def make(directory: Path, team: str | None = None, agents: int = 0, run: str | None = None,
         workers: int = 0, hosts: list[str] | None = None) -> Path:
    """Make a security directory: a credential per process, the router's dictionary and
    policy, and with `hosts` (the routers' addresses) a run CA and router certificate."""
    if team is None and run is None:
        raise AuthError("a security directory is made for a team, a training run or both")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    users, zids = [], {agent_user(i): new_zid() for i in range(agents if team else 0)}
    p = _Policy()
    if team is not None:
        team_policy(p, team, agents, list(zids.values()))
        users += list(TEAM_ROLES) + [agent_user(i) for i in range(agents)]
    if run is not None:
        training_policy(p, run, workers)
        users += ["trainer"] + [worker_user(s) for s in range(workers)]
    if hosts:
        make_tls(directory / TLS, hosts)
    lines = []
    for user in users:
        password = secrets.token_urlsafe(24)
        lines.append(f"{user}:{password}")
        cred = {"user": user, "password": password, "team": team, "run": run,
                **({"zid": zids[user]} if user in zids else {})}
        if hosts:
            cred["ca"] = f"{TLS}/ca.pem"
        _write_secret(directory / f"{user}.json", json.dumps(cred, indent=2))
    _write_secret(directory / USERS, "\n".join(lines) + "\n")
    (directory / ACL).write_text(json.dumps(p.config(), indent=1))
    (directory / META).write_text(json.dumps({"team": team, "agents": agents, "run": run,
                                              "workers": workers, "hosts": hosts or []},
                                             indent=2))
    return directory


# --- using them ------------------------------------------------------------------------------


@dataclass
class Credential:
    user: str
    password: str
    ca: Path | None  # the run CA, to verify a tls/ router
    zid: str | None = None  # the session id it is bound to (an agent's)


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode & 0o777
    if mode & 0o077:
        raise AuthError(f"{path} is readable by others (mode {mode:o}): chmod 600 {path}")


def load_credential(path: str | Path) -> Credential:
    path = Path(path)
    try:
        _check_private(path)
        data = json.loads(path.read_text())
        ca = data.get("ca")
        zid = data.get("zid")
        if zid is not None and not isinstance(zid, str):
            raise TypeError(f"zid {zid!r}")
        return Credential(user=data["user"], password=data["password"],
                          ca=(path.parent / ca) if ca else None, zid=zid)
    except FileNotFoundError:
        raise AuthError(f"no credential file {path}") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise AuthError(f"{path} is not a credential file ({e!r})") from None


def credential_team(path: str | Path) -> str:
    """The team a credential file was made for (AuthError if none)."""
    load_credential(path)  # its mode and form first
    team = json.loads(Path(path).read_text()).get("team")
    if not isinstance(team, str):
        raise AuthError(f"{path} was not made for a team")
    return team


def apply_client(config, cred: Credential, zid: str | None = None) -> None:
    """A client's identity (and the CA that vouches for a tls/ router); its session id
    the credential's, or `zid` (a test's second session of an agent's credential)."""
    if (zid or cred.zid) is not None:
        config.insert_json5("id", json.dumps(zid or cred.zid))
    config.insert_json5("transport/auth/usrpwd/user", json.dumps(cred.user))
    config.insert_json5("transport/auth/usrpwd/password", json.dumps(cred.password))
    if cred.ca is not None:
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(cred.ca)))


def apply_router(config, directory: str | Path) -> None:
    """A router of the run: the dictionary, the policy, its own identity towards other
    routers, and (where the directory has them) the TLS certificates, mutual."""
    d = Path(directory)
    for name in (USERS, ACL):
        if not (d / name).exists():
            raise AuthError(f"{d} is not a security directory (no {name}); make one with "
                            f"python -m belief_service.transport.auth")
    _check_private(d / USERS)
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(d / USERS)))
    if (d / "router.json").exists():  # its login at the other routers (a team's run)
        cred = load_credential(d / "router.json")
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(cred.user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(cred.password))
    config.insert_json5("access_control", (d / ACL).read_text())
    tls = d / TLS
    if (tls / "router.pem").exists():
        _check_private(tls / "router.key")
        for k, v in (("root_ca_certificate", tls / "ca.pem"),
                     ("listen_certificate", tls / "router.pem"),
                     ("listen_private_key", tls / "router.key"),
                     ("connect_certificate", tls / "router.pem"),
                     ("connect_private_key", tls / "router.key")):
            config.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
        config.insert_json5("transport/link/tls/enable_mtls", "true")
        config.insert_json5("transport/link/tls/verify_name_on_connect", "true")


def meta(directory: str | Path) -> dict:
    try:
        return json.loads((Path(directory) / META).read_text())
    except (OSError, ValueError) as e:
        raise AuthError(f"{directory} is not a security directory ({e})") from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m belief_service.transport.auth", description=(
        "Make a security directory for a run on several machines: copy it (scp -r; it "
        "holds secrets) to every machine, give `aid run --security DIR`, each standalone "
        "router `--security DIR`, each process its own DIR/<user>.json."))
    ap.add_argument("directory", type=Path)
    ap.add_argument("--team", default=None, help="team name (aid/<team>/)")
    ap.add_argument("--agents", type=int, default=0, help="agents of the team")
    ap.add_argument("--run", default=None, help="training run name (aid/train/<run>/)")
    ap.add_argument("--workers", type=int, default=0, help="rollout worker slots")
    ap.add_argument("--host", action="append", default=[],
                    help="a router's address (repeatable): makes the run CA and a TLS "
                         "certificate valid for these addresses")
    args = ap.parse_args(argv)
    try:
        if args.team is not None:
            keys.check_team(args.team)
        make(args.directory, args.team, args.agents, args.run, args.workers, args.host)
    except (AuthError, ValueError) as e:
        ap.error(str(e))
    users = sorted(p.stem for p in args.directory.glob("*.json") if p.name not in (ACL, META))
    print(f"security directory {args.directory}: users {', '.join(users)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
