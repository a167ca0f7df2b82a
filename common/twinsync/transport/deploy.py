"""The secure deployment: one Zenoh router, every service a client of it over mutual TLS, and access control
by role on the key layout (pure: it builds configurations, it opens nothing).

Each role has a certificate whose common name is the role (``deploy/make-certs.sh``). The router authenticates
every client by its certificate and applies, default deny:

* every role may subscribe, follow liveliness tokens, and receive what is published (egress);
* a role may declare only its own liveliness token ``alive/<role>`` (:data:`TOKENS`; a replay the plant's and the
  proxy's, which it stands in for): a certificate of another role cannot fake a service the others wait for;
* what a role may *put* (ingress) is only its own keys of the layout (:data:`PUTS`): the plant its uplink,
  truth and start/end (its OPC UA server, ``twinsync up --plant-opcua``, runs as the plant's role too: the plant's
  tokens and puts include its ``opcua`` ones); the proxy its cloud frames, link events and link changes; the twin
  its output (each of these also as lockstep batches, and each service its own rejections); the evaluator
  ``done`` and the lockstep credit; a replay what the plant and the proxy put (it stands in for them);
* the proxy alone may serve the link's queryable, and the operator alone may query it (``twinsync net``);
* the plant (or a replay) alone may serve the retained start and end (queryables on ``control/start`` and
  ``control/end``), which every role may query (a service that joins late gets them so).

So a valid certificate of the wrong role cannot spoof another role's messages (its puts are dropped at the
router), and a client without a certificate signed by the run's CA cannot connect at all.

A fleet's run (``<namespace>/fleet/...``) has its own rules (:func:`fleet_access_control`): the same idea on the
fleet's keys, with each role's liveliness tokens its own too and the shard hand-over the twin processes' alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from twinsync.config import RunConfig
from twinsync.wire.messages import Keys

ROLES = ("router", "plant", "proxy", "twin", "evaluator", "replay", "operator")
#: the keys (below ``<namespace>/<plant>/``) each role may put
PUTS: dict[str, tuple[str, ...]] = {
    "plant": ("uplink", "truth", "control/start", "control/end", "batch/uplink", "batch/truth", "rejected/plant",
              "rejected/opcua"),
    "proxy": ("cloud", "link", "net", "batch/link", "batch/cloud", "rejected/proxy"),
    "twin": ("twin", "batch/twin", "rejected/twin"),
    "evaluator": ("control/done", "credit"),
    "replay": ("uplink", "truth", "cloud", "link", "control/start", "control/end"),
    "operator": (),
}
#: the liveliness tokens (below ``<namespace>/<plant>/``) each role may declare: its own
TOKENS: dict[str, tuple[str, ...]] = {
    "plant": ("alive/plant", "alive/opcua"), "proxy": ("alive/proxy",), "twin": ("alive/twin",),
    "evaluator": ("alive/evaluator",), "replay": ("alive/plant", "alive/proxy"), "operator": (),
}
_FOLLOW = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "liveliness_token"]

#: a fleet's keys (below ``<namespace>/fleet/``, :data:`twinsync.fleet.spec.FLEET_ID`) each role may put: its batch
#: streams (``cloud/<b>`` and ``twin/<b>`` a sharded fleet's buckets), start/end and done, its own rejections
FLEET_PUTS: dict[str, tuple[str, ...]] = {
    "plant": ("uplink", "truth", "control/start", "control/end", "rejected/plant"),
    "proxy": ("cloud", "cloud/*", "link", "rejected/proxy"),
    "twin": ("twin", "twin/*", "rejected/twin"),
    "evaluator": ("control/done",),
    "operator": (),
}
#: a fleet's liveliness tokens each role may declare: its own ``alive/<role>`` (a sharded twin process's
#: ``alive/twin-<worker>``) and the twin processes' shard tokens ``twins/<worker>`` (the live set every worker
#: assigns buckets from: a token of another role would be a worker that never serves)
FLEET_TOKENS: dict[str, tuple[str, ...]] = {
    "plant": ("alive/plant",), "proxy": ("alive/proxy",), "evaluator": ("alive/evaluator",),
    "twin": ("alive/twin", "alive/twin-$*", "twins/*"), "operator": (),
}
#: a sharded fleet's state hand-over (``services/fleet/shard.py``): the twin processes alone serve and query
#: ``shard/<worker>/<bucket>`` (and ``shard/<worker>/serving``)
FLEET_SHARD = "shard/**"
LAYOUTS = ("pair", "fleet")  # what a router's access control covers: one plant's run, or a fleet's


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def _follow_rules(every: str) -> list[dict[str, Any]]:
    """Every role's: subscribe and follow liveliness (ingress, declaring a token excepted), and receive what is
    published and every token (egress), on all of ``every``."""
    return [_rule("follow", [m for m in _FOLLOW if m != "liveliness_token"], "ingress", [every]),
            _rule("follow-out", _FOLLOW, "egress", [every]),
            _rule("receive", ["put", "delete", "reply"], "egress", [every])]


def _own_rules(keys: Keys, puts: dict[str, tuple[str, ...]],
               tokens: dict[str, tuple[str, ...]]) -> list[dict[str, Any]]:
    """Each role's ``put-<role>`` (its keys of ``puts``) and ``token-<role>`` (its liveliness tokens of ``tokens``)
    rules, below ``keys.prefix``; none for a role that owns nothing of the kind."""
    return [_rule(f"{kind}-{role}", [message], "ingress", [f"{keys.prefix}/{k}" for k in own[role]])
            for role in puts for kind, message, own in (("put", "put", puts), ("token", "liveliness_token", tokens))
            if own[role]]


def _policies(roles, ids_of) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    subjects = [{"id": f"subject-{role}", "cert_common_names": [role]} for role in roles]
    policies = [{"id": f"policy-{role}", "rules": ids_of(role), "subjects": [f"subject-{role}"]} for role in roles]
    return subjects, policies


def access_control(keys: Keys, layout: str = "pair") -> dict[str, Any]:
    """The router's ``access_control`` section for one plant's run (module docstring), or (``layout="fleet"``,
    ``keys`` the fleet's: :func:`fleet_access_control`) a fleet's."""
    if layout == "fleet":
        return fleet_access_control(keys)
    if layout != "pair":
        raise ValueError(f"unknown layout {layout!r} (one of {', '.join(LAYOUTS)})")
    every = f"{keys.namespace}/**"
    retained = [keys.control("start"), keys.control("end")]
    rules: list[dict[str, Any]] = [
        *_follow_rules(every),
        {"id": "serve-net", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [keys.net]},
        {"id": "answer-net", "messages": ["query"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [keys.net]},
        {"id": "ask-net", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": [keys.net]},
        {"id": "serve-start", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": retained},
        {"id": "answer-start", "messages": ["query"], "flows": ["egress"], "permission": "allow",
         "key_exprs": retained},
        {"id": "ask-start", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": retained},
    ]

    def ids_of(role: str) -> list[str]:
        ids = ["follow", "follow-out", "receive", "ask-start"]
        ids += [f"{kind}-{role}" for kind, own in (("put", PUTS), ("token", TOKENS)) if own[role]]
        if role == "proxy":
            ids += ["serve-net", "answer-net"]
        if role == "operator":
            ids.append("ask-net")
        if role in ("plant", "replay"):
            ids += ["serve-start", "answer-start"]
        return ids

    rules += _own_rules(keys, PUTS, TOKENS)
    subjects, policies = _policies(PUTS, ids_of)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def fleet_access_control(keys: Keys) -> dict[str, Any]:
    """The router's ``access_control`` section for a fleet's run (``keys``: ``<namespace>/fleet``), default deny:
    every role may subscribe and follow liveliness and receive what is published; it may put only its own keys
    (:data:`FLEET_PUTS`) and declare only its own liveliness tokens (:data:`FLEET_TOKENS`); the twin processes
    alone serve and ask the shard hand-over (:data:`FLEET_SHARD`). There is no replay of a fleet: the replay's
    certificate is refused everything."""
    every, shard = f"{keys.namespace}/**", [f"{keys.prefix}/{FLEET_SHARD}"]
    rules: list[dict[str, Any]] = [
        *_follow_rules(every),
        _rule("serve-shard", ["declare_queryable", "reply"], "ingress", shard),
        _rule("answer-shard", ["query"], "egress", shard),
        _rule("ask-shard", ["query"], "ingress", shard),
    ]
    rules += _own_rules(keys, FLEET_PUTS, FLEET_TOKENS)

    def ids_of(role: str) -> list[str]:
        ids = ["follow", "follow-out", "receive"]
        ids += [f"{kind}-{role}" for kind, own in (("put", FLEET_PUTS), ("token", FLEET_TOKENS)) if own[role]]
        return ids + (["serve-shard", "answer-shard", "ask-shard"] if role == "twin" else [])

    subjects, policies = _policies(FLEET_PUTS, ids_of)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _tls(certs: Path, role: str, side: str) -> dict[str, Any]:
    return {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
            f"{side}_private_key": str(certs / f"{role}.key"), f"{side}_certificate": str(certs / f"{role}.pem")}


def router_config(certs: Path, endpoint: str, keys: Keys, layout: str = "pair") -> dict[str, Any]:
    """The router's Zenoh configuration: listen on ``endpoint`` (``tls/localhost:PORT``), mTLS, access control
    (:func:`access_control` of ``layout``)."""
    return {"mode": "router", "listen": {"endpoints": [endpoint]}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": _tls(certs, "router", "listen")}},
            "access_control": access_control(keys, layout)}


def client_config(certs: Path, role: str, endpoint: str) -> dict[str, Any]:
    """A role's Zenoh configuration: a client of the router at ``endpoint`` with the role's certificate."""
    if role not in PUTS:
        raise ValueError(f"unknown role {role!r} (known: {', '.join(PUTS)})")
    return {"mode": "client", "listen": {"endpoints": []}, "connect": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": _tls(certs, role, "connect")}}}


def certificate_role(path: str | Path) -> str:
    """The role a certificate is for: its subject's common name (ValueError naming the file if it is unreadable or
    has none)."""
    import ssl

    try:
        decoded = ssl._ssl._test_decode_cert(str(path))  # the standard library's own PEM reader (no private key)
    except (OSError, ssl.SSLError) as exc:
        raise ValueError(f"cannot read the certificate {path} ({exc})") from None
    names = [v for rdn in decoded.get("subject", ()) for k, v in rdn if k == "commonName"]
    if not names:
        raise ValueError(f"the certificate {path} has no common name (make certificates with deploy/make-certs.sh)")
    return names[0]


def role_problem(service: str, role: str) -> str | None:
    """Why a service cannot run with a certificate for ``role``, as the end of a sentence that names the
    certificate (None: it can): the router would drop the puts
    of every key the role does not own (:data:`PUTS`), so such a service would run and never be heard."""
    own = PUTS.get(service)
    if own is None or role == service:
        return None
    if role in PUTS and set(own) <= set(PUTS[role]):  # e.g. a replay's certificate may stand in for a plant
        return None
    return (f"is for the role {role!r}, not {service!r}: the router would deny this service's puts on "
            f"{', '.join(own) or 'any key'} (use the {service}'s certificate, {service}.pem)")


def missing_certs(certs: Path, roles: tuple[str, ...] = ROLES) -> list[str]:
    """The certificate files of ``roles`` (and the CA) that ``certs`` lacks."""
    need = ["ca.pem"] + [f"{r}.{ext}" for r in roles for ext in ("pem", "key")]
    return [n for n in need if not (certs / n).is_file()]


def write_configs(certs: str | Path, out: str | Path, *, connect: str, listen: str,
                  namespace: str = RunConfig.namespace, plant: str = RunConfig.plant_id,
                  layout: str = "pair") -> list[Path]:
    """The router's (listening on ``listen``) and every role's (connecting to ``connect``) Zenoh configuration as
    ``out/<role>.json5``, naming the certificates in ``certs`` (the folder as the services will see it: in a
    container, its mount point), for ``deploy/compose.yaml``, the systemd units or ``zenohd -c
    out/router.json5``; the paths written. ``layout="fleet"``: a fleet's run (``plant`` its
    :data:`twinsync.fleet.spec.FLEET_ID`), :func:`fleet_access_control`."""
    import json

    certs, out = Path(certs), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "router.json5"]
    written[0].write_text(json.dumps(router_config(certs, listen, Keys(namespace, plant), layout), indent=2))
    for role in PUTS:
        path = out / f"{role}.json5"
        path.write_text(json.dumps(client_config(certs, role, connect), indent=2))
        written.append(path)
    return written


__all__ = ["FLEET_PUTS", "FLEET_SHARD", "FLEET_TOKENS", "LAYOUTS", "PUTS", "ROLES", "TOKENS", "access_control",
           "certificate_role", "client_config", "fleet_access_control", "missing_certs", "role_problem",
           "router_config", "write_configs"]
