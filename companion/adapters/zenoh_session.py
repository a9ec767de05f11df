"""Zenoh session configurations for a vehicle, a ground station and a fleet router.

All three are built from :class:`companion.config.ZenohConfig` (or router arguments) as
plain JSON-ready dicts, so they can be printed, written to a file for ``zenohd``, or
turned into a :class:`zenoh.Config` by :func:`to_zenoh`.

Security model (zenoh's own mechanisms, no broker of ours):

* Authentication: zenoh ``usrpwd``. The router holds the ``user:password`` dictionary;
  vehicles and ground stations present their user name and password.
* Authorisation: the router's ``access_control`` (default deny). Ground-station users may
  query ``flatfield/*/field`` and ``flatfield/*/command`` and receive state, events and
  liveliness; vehicle ``V`` may publish only ``flatfield/V/state`` and
  ``flatfield/V/events``, answer only queries on its own keys, and receive the
  others' state (fleet awareness). ACL subjects are user names, which the router has
  authenticated (zenoh ids are not authenticated, so they are never used).
* Topology: with authentication on, a vehicle or ground station listens on nothing and
  gossip discovery is off, so it talks to the router only -- a peer-to-peer link would
  bypass the router's ACL.
* TLS: ``tls/`` endpoints use ``transport/link/tls`` with the configured root CA.
"""
from __future__ import annotations

import json
import os
import stat
from collections.abc import Iterable, Mapping
from pathlib import Path

from companion.config import ZenohConfig

__all__ = ["ZenohSetupError", "endpoints", "read_password", "session_config",
           "router_config", "router_acl", "to_zenoh", "open_session", "KEYS"]

PREFIX = "flatfield"
# The per-vehicle key suffixes (DESIGN.md, zenoh key space).
KEYS = ("field", "state", "events", "command", "alive")


class ZenohSetupError(ValueError):
    """A zenoh setting that cannot work (names the key and the problem)."""


def endpoints(text: str | Iterable[str]) -> list[str]:
    """Comma-separated (or listed) endpoints, checked for the ``proto/address`` form."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out = [e.strip() for e in items if e.strip()]
    for e in out:
        proto, _, addr = e.partition("/")
        if not proto or not addr:
            raise ZenohSetupError(f"zenoh endpoint {e!r}: expected PROTO/ADDRESS, e.g. "
                                  "tcp/127.0.0.1:7447")
    return out


def read_password(path: str) -> str:
    """The password in ``path`` (first line). Refused if group or others can read it,
    as ssh does with keys: a readable password is a shared password."""
    try:
        st = os.stat(path)
        text = Path(path).read_text()
    except OSError as exc:
        raise ZenohSetupError(f"zenoh.password_file {path!r}: cannot read: {exc.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ZenohSetupError(f"zenoh.password_file {path!r}: readable by others "
                              f"(mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
    password = text.splitlines()[0].strip() if text.strip() else ""
    if not password:
        raise ZenohSetupError(f"zenoh.password_file {path!r}: empty")
    return password


def _base(mode: str, listen: list[str], connect: list[str], multicast: bool,
          gossip: bool) -> dict:
    # listen is always written out: zenoh's default for a peer is tcp/[::]:0, i.e. a
    # port open on every interface, which is not what "listen on nothing" means.
    return {"mode": mode,
            "listen": {"endpoints": listen},
            "connect": {"endpoints": connect},
            "scouting": {"multicast": {"enabled": multicast}, "gossip": {"enabled": gossip}}}


def _tls(root_ca: str, certificate: str = "", private_key: str = "") -> dict:
    tls: dict = {}
    if root_ca:
        tls["root_ca_certificate"] = root_ca
    if certificate:
        tls["listen_certificate"] = certificate
    if private_key:
        tls["listen_private_key"] = private_key
    return tls


def session_config(cfg: ZenohConfig, *, password: str | None = None) -> dict:
    """Config of a vehicle's or a ground station's session (both connect to a router or
    to each other; they differ only in what the router's ACL lets them do).

    ``password`` overrides ``cfg.password_file`` (e.g. read once at start)."""
    listen, connect = endpoints(cfg.listen), endpoints(cfg.connect)
    secured = bool(cfg.user)
    if secured and listen:
        raise ZenohSetupError("zenoh.listen: must be empty with zenoh.user set -- an "
                              "authenticated session talks to the router only, where the "
                              "access control is enforced")
    if secured and not connect:
        raise ZenohSetupError("zenoh.connect: a router endpoint is needed with zenoh.user set")
    out = _base(cfg.mode, listen, connect, cfg.scouting and not secured,
                gossip=not secured)
    transport: dict = {}
    if secured:
        if password is None:
            if not cfg.password_file:
                raise ZenohSetupError("zenoh.password_file: required with zenoh.user set")
            password = read_password(cfg.password_file)
        transport["auth"] = {"usrpwd": {"user": cfg.user, "password": password}}
    tls = _tls(cfg.tls_root_ca)
    if tls:
        transport["link"] = {"tls": tls}
    if transport:
        out["transport"] = transport
    return out


def _rule(rid: str, messages: list[str], flow: str, keys: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow",
            "key_exprs": keys}


def router_acl(ground_users: Iterable[str], vehicles: Mapping[str, str]) -> dict:
    """The router's ``access_control`` section (default deny).

    ``vehicles`` maps vehicle id -> zenoh user name. Flows are seen from the router: what
    a remote sends arrives as ingress, what the router forwards to it is egress."""
    ground_users = sorted(set(ground_users))
    fleet = {k: f"{PREFIX}/*/{k}" for k in KEYS}
    rules = [
        _rule("ground-asks", ["query"], "ingress", [fleet["field"], fleet["command"]]),
        _rule("ground-listens", ["declare_subscriber"], "ingress",
              [fleet["state"], fleet["events"]]),
        _rule("ground-liveliness", ["declare_liveliness_subscriber", "liveliness_query"],
              "ingress", [fleet["alive"]]),
        _rule("ground-receives", ["put"], "egress", [fleet["state"], fleet["events"]]),
        _rule("ground-answers", ["reply"], "egress", [fleet["field"], fleet["command"]]),
        _rule("ground-sees", ["declare_queryable"], "egress", [fleet["field"], fleet["command"]]),
        _rule("ground-sees-alive", ["liveliness_token"], "egress", [fleet["alive"]]),
        # Every vehicle hears every vehicle's state (neighbour repulsion).
        _rule("vehicle-neighbours", ["declare_subscriber"], "ingress", [fleet["state"]]),
        _rule("vehicle-neighbours-data", ["put"], "egress", [fleet["state"]]),
    ]
    subjects = [{"id": "ground", "usernames": ground_users}] if ground_users else []
    policies = [{"id": "ground", "subjects": ["ground"],
                 "rules": [r["id"] for r in rules if r["id"].startswith("ground")]}] if ground_users else []
    for vid, user in sorted(vehicles.items()):
        if not vid or "/" in vid or "*" in vid or "$" in vid:
            raise ZenohSetupError(f"vehicle id {vid!r}: must be one key chunk (no / * $)")
        own = {k: f"{PREFIX}/{vid}/{k}" for k in KEYS}
        mine = [
            _rule(f"{vid}-publishes", ["put"], "ingress", [own["state"], own["events"]]),
            _rule(f"{vid}-serves", ["declare_queryable", "reply"], "ingress",
                  [own["field"], own["command"]]),
            _rule(f"{vid}-alive", ["liveliness_token"], "ingress", [own["alive"]]),
            _rule(f"{vid}-queried", ["query"], "egress", [own["field"], own["command"]]),
            # Subscriptions reach the vehicle as declared (e.g. flatfield/*/state), and a
            # publisher sends only where it knows of a subscriber: a rule naming only
            # the vehicle's own key would silence it.
            _rule(f"{vid}-watched", ["declare_subscriber"], "egress",
                  [fleet["state"], fleet["events"]]),
        ]
        rules += mine
        subjects.append({"id": f"vehicle-{vid}", "usernames": [user]})
        policies.append({"id": f"vehicle-{vid}", "subjects": [f"vehicle-{vid}"],
                         "rules": [r["id"] for r in mine]
                         + ["vehicle-neighbours", "vehicle-neighbours-data"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_config(listen: Iterable[str], *, connect: Iterable[str] = (),
                  dictionary_file: str = "", ground_users: Iterable[str] = (),
                  vehicles: Mapping[str, str] | None = None, tls_root_ca: str = "",
                  tls_certificate: str = "", tls_private_key: str = "",
                  scouting: bool = False) -> dict:
    """Config of a fleet router (zenoh router mode). With ``dictionary_file`` (lines of
    ``user:password``) every connecting session must authenticate, and the ACL of
    :func:`router_acl` applies; without it the router routes everything (a lab setup)."""
    listen_l = endpoints(list(listen))
    if not listen_l:
        raise ZenohSetupError("router: at least one listen endpoint is needed")
    out = _base("router", listen_l, endpoints(list(connect)), scouting, gossip=scouting)
    transport: dict = {}
    if dictionary_file:
        if not Path(dictionary_file).is_file():
            raise ZenohSetupError(f"router users file {dictionary_file!r}: no such file")
        transport["auth"] = {"usrpwd": {"dictionary_file": str(dictionary_file)}}
        out["access_control"] = router_acl(ground_users, vehicles or {})
    elif ground_users or vehicles:
        raise ZenohSetupError("router: ground users and vehicles need a users file "
                              "(access control without authentication would trust anyone)")
    tls = _tls(tls_root_ca, tls_certificate, tls_private_key)
    if tls:
        transport["link"] = {"tls": tls}
    if transport:
        out["transport"] = transport
    return out


def to_zenoh(config: dict):
    """A :class:`zenoh.Config` from one of the dicts above."""
    import zenoh

    return zenoh.Config.from_json5(json.dumps(config))


def open_session(config: dict):
    """Open a zenoh session (blocking: connects to the configured endpoints)."""
    import zenoh

    return zenoh.open(to_zenoh(config))
