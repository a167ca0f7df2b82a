"""Make a secure deployment's files: ``twinsync deploy init DIR [--host HOST ...]``.

Writes, in a new folder DIR:

* ``DIR/certs/``: one certificate and key per role (router, plant, proxy, twin, evaluator, replay, operator; the
  common name is the role, which the router's access control matches), the CA's certificate (``ca.pem``) and the
  run secret (``run.secret``, every service's ``--secret``): what the services mount, keys mode 0600;
* ``DIR/ca/ca.key``: the CA's private key, kept apart (a 0700 folder): only who makes new certificates needs it, no
  service does;
* ``DIR/opcua/``: with the [opcua] extra, the OPC UA application certificates (Basic256Sha256 sign-and-encrypt,
  self-signed): ``plant-opcua.der`` for the simulated plant's server (``--certificate``; it trusts ``edge.der``
  only: ``--trust``) and ``edge.der`` for the edge (``[edge.opcua] certificate``; ``server_certificate`` the
  server's), each with its key (``*-key.pem``, mode 0600); without the extra it says how to make them;
* ``DIR/zenoh/``: the router's and each role's Zenoh configuration (mutual TLS, the access control by role,
  :func:`twinsync.transport.deploy.write_configs`), naming the certificates as the services see them (``--certs-at``,
  default ``/certs``: compose's mount point).

``deploy/compose.yaml`` and ``deploy/systemd`` run from what it wrote (docs/deploy.md). An existing DIR is never
written into (one line, exit 2). Needs openssl.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

from twinsync.config import RunConfig
from twinsync.services.cli import args as ca


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["init"], help="init: make the deployment's certificates, secret and configs")
    p.add_argument("dir", type=Path, metavar="DIR", help="the folder to create (it must not exist)")
    p.add_argument("--host", action="append", default=None, metavar="HOST",
                   help="a name or address the router is reached by (repeatable; default router, localhost, 127.0.0.1)")
    p.add_argument("--certs-at", default="/certs", metavar="PATH",
                   help="where the services see DIR/certs (default /certs, compose's mount point)")
    p.add_argument("--port", type=int, default=7447, help="the router's TLS port (default 7447)")
    p.add_argument("--namespace", default=RunConfig.namespace, help=f"key namespace (default {RunConfig.namespace})")
    p.add_argument("--plant-id", default=RunConfig.plant_id, help=f"plant id (default {RunConfig.plant_id})")


def run(args: argparse.Namespace) -> int:
    from twinsync.transport import deploy as deploy_module
    from twinsync.transport.deploy import write_configs

    out = Path(args.dir).resolve()
    if out.exists() or out.is_symlink():
        raise ca.UsageError(f"{args.dir} exists: a deployment folder is made new, never written into")
    if not out.parent.is_dir():
        raise ca.UsageError(f"{out.parent} is not a folder")
    hosts = args.host or ["router", "localhost", "127.0.0.1"]
    script = Path(deploy_module.__file__).with_name("make-certs.sh")
    out.mkdir(mode=0o700)
    certs, ca_dir = out / "certs", out / "ca"
    r = subprocess.run(["bash", str(script), str(certs), *hosts], capture_output=True, text=True)
    if r.returncode != 0:
        raise ca.UsageError(f"cannot make certificates in {certs} ({r.stderr.strip() or r.returncode})")
    ca_dir.mkdir(mode=0o700)
    (certs / "ca.key").rename(ca_dir / "ca.key")  # only a new certificate needs it: no service mounts it
    for leftover in certs.glob("*.srl"):
        leftover.rename(ca_dir / leftover.name)
    endpoint = f"tls/{hosts[0]}:{args.port}"
    written = write_configs(args.certs_at, out / "zenoh", connect=endpoint, listen=f"tls/0.0.0.0:{args.port}",
                            namespace=args.namespace, plant=args.plant_id)
    print(f"deployment in {out}: certificates and run.secret in certs/ (mount it at {args.certs_at}), the CA key "
          f"apart in ca/, {len(written)} Zenoh configurations in zenoh/ (the router on {endpoint})")
    _opcua_certificates(out / "opcua", hosts)
    return 0


def _opcua_certificates(folder: Path, hosts: list[str]) -> None:
    """The OPC UA server's and the edge's application certificates in ``folder``, or how to make them."""
    import importlib.util

    if importlib.util.find_spec("asyncua") is None:
        print("OPC UA certificates: none made (no [opcua] extra); pip install 'twinsync[opcua]' and run `twinsync "
              "deploy init` again, or make them with any OPC UA tool (Basic256Sha256, an application URI each)")
        return
    from twinsync.services.edge.ua import make_certificate

    folder.mkdir(mode=0o700)
    for role in ("plant-opcua", "edge"):
        make_certificate(folder, role, hosts)
    print(f"OPC UA certificates in {folder.name}/: plant-opcua.der (the server's, trusting edge.der) and edge.der "
          f"(the edge's), keys beside them (docs/running.md, 'OPC UA')")
