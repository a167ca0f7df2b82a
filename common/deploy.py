"""The secure deployment: one Zenoh router, every service a client of it over mutual TLS, and access control
by role on the key layout (pure: it builds configurations, it opens nothing).

Each role has a certificate whose common name is the role (``deploy/make-certs.sh``). The router authenticates
every client by its certificate and applies, default deny:

* every role may subscribe, hold and follow liveliness tokens, and receive what is published (egress);
* what a role may *put* (ingress) is only its own keys of the layout (:data:`PUTS`): the plant its uplink,
  truth and start/end; the proxy its cloud frames, link events and link changes; the twin its output (each of
  these also as lockstep batches, and each service its own rejections); the evaluator ``done`` and the lockstep
  credit; a replay what the plant and the proxy put (it stands in for them);
* the proxy alone may serve the link's queryable, and the operator alone may query it (``twinsync net``);
* the plant (or a replay) alone may serve the retained start and end (queryables on ``control/start`` and
  ``control/end``), which every role may query (a service that joins late gets them so).

So a valid certificate of the wrong role cannot spoof another role's messages (its puts are dropped at the
router), and a client without a certificate signed by the run's CA cannot connect at all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from twinsync.wire import Keys

ROLES = ("router", "plant", "proxy", "twin", "evaluator", "replay", "operator")
#: the keys (below ``<namespace>/<plant>/``) each role may put
PUTS: dict[str, tuple[str, ...]] = {
    "plant": ("uplink", "truth", "control/start", "control/end", "batch/uplink", "batch/truth", "rejected/plant"),
    "proxy": ("cloud", "link", "net", "batch/link", "batch/cloud", "rejected/proxy"),
    "twin": ("twin", "batch/twin", "rejected/twin"),
    "evaluator": ("control/done", "credit"),
    "replay": ("uplink", "truth", "cloud", "link", "control/start", "control/end"),
    "operator": (),
}
_FOLLOW = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "liveliness_token"]


def access_control(keys: Keys) -> dict[str, Any]:
    """The router's ``access_control`` section for one plant's run (module docstring)."""
    every = f"{keys.namespace}/**"
    retained = [keys.control("start"), keys.control("end")]
    rules: list[dict[str, Any]] = [
        {"id": "follow", "messages": _FOLLOW, "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": [every]},
        {"id": "receive", "messages": ["put", "delete", "reply"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [every]},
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
    policies = []
    for role, own in PUTS.items():
        ids = ["follow", "receive", "ask-start"]
        if own:
            rules.append({"id": f"put-{role}", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": [f"{keys.prefix}/{k}" for k in own]})
            ids.append(f"put-{role}")
        if role == "proxy":
            ids += ["serve-net", "answer-net"]
        if role == "operator":
            ids.append("ask-net")
        if role in ("plant", "replay"):
            ids += ["serve-start", "answer-start"]
        policies.append({"id": f"policy-{role}", "rules": ids, "subjects": [f"subject-{role}"]})
    subjects = [{"id": f"subject-{role}", "cert_common_names": [role]} for role in PUTS]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _tls(certs: Path, role: str, side: str) -> dict[str, Any]:
    return {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
            f"{side}_private_key": str(certs / f"{role}.key"), f"{side}_certificate": str(certs / f"{role}.pem")}


def router_config(certs: Path, endpoint: str, keys: Keys) -> dict[str, Any]:
    """The router's Zenoh configuration: listen on ``endpoint`` (``tls/localhost:PORT``), mTLS, access control."""
    return {"mode": "router", "listen": {"endpoints": [endpoint]}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": _tls(certs, "router", "listen")}},
            "access_control": access_control(keys)}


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


def write_configs(certs: str | Path, out: str | Path, *, connect: str, listen: str, namespace: str = "twinsync",
                  plant: str = "p0") -> list[Path]:
    """The router's (listening on ``listen``) and every role's (connecting to ``connect``) Zenoh configuration as
    ``out/<role>.json5``, naming the certificates in ``certs`` (the folder as the services will see it: in a
    container, its mount point), for ``deploy/compose.yaml``, the systemd units or ``zenohd -c
    out/router.json5``; the paths written."""
    import json

    certs, out = Path(certs), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "router.json5"]
    written[0].write_text(json.dumps(router_config(certs, listen, Keys(namespace, plant)), indent=2))
    for role in PUTS:
        path = out / f"{role}.json5"
        path.write_text(json.dumps(client_config(certs, role, connect), indent=2))
        written.append(path)
    return written
