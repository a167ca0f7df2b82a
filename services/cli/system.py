"""What ``twinsync up`` and ``twinsync up --fleet`` share: the model they run with, the checks of the deployment
flags, and the secure deployment (certificates, Zenoh configurations, the router)."""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

from twinsync.config import RunConfig
from twinsync.services.cli import args as ca
from twinsync.services.cli.run_args import output_file


def resolve_model(cfg: RunConfig, given=None):
    """The model given, or the cached one for ``cfg`` (identified, with a progress line, on a miss)."""
    if given is not None:
        return given, None
    return ca.cached_model_or_refuse(cfg, lambda: ca.progress(
        f"identifying the model ({cfg.identify.duration_s:g} s closed-loop experiment, seed {cfg.seed}); "
        "cached for next time..."))


def secure(cfg: RunConfig, tmp: Path, certs: Path | None, names: list[str] | None = None, layout: str = "pair"):
    """The secure deployment in ``tmp``: certificates (given, or fresh), the router's and each role's Zenoh
    configuration (``layout``: one plant's run or a fleet's, :func:`twinsync.transport.deploy.access_control`), the
    router started; (each service's flags -- of ``names``, default the pair's; ``twin-t0`` runs as the role
    ``twin`` --, the router process, how an operator reaches it)."""
    from twinsync.services.runtime.launcher import SERVICES
    from twinsync.transport import deploy as deploy_module
    from twinsync.transport.deploy import write_configs
    from twinsync.transport.zenoh_session import free_ports

    if certs is None:
        certs = tmp / "certs"
        script = Path(deploy_module.__file__).with_name("make-certs.sh")
        r = subprocess.run(["bash", str(script), str(certs)], capture_output=True, text=True)
        if r.returncode != 0:
            raise ca.UsageError(f"--deploy secure: cannot make certificates ({r.stderr.strip() or r.returncode}); "
                                "give --certs DIR")
    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    write_configs(certs, tmp, connect=endpoint, listen=endpoint, namespace=cfg.namespace, plant=cfg.plant_id,
                  layout=layout)
    flags = {name: ["--zenoh-config", str(tmp / f"{name.split('-')[0]}.json5")] for name in (names or SERVICES)}
    router = subprocess.Popen([sys.executable, "-m", "twinsync.services.runtime.router", "--zenoh-config",
                               str(tmp / "router.json5")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = router.stdout.readline() if router.stdout else ""
    if line.strip() != "router: up":
        err = router.stderr.read().strip() if router.stderr else ""
        raise ca.UsageError(f"--deploy secure: the router did not start ({err or line.strip()})")
    ca.progress(f"up: secure deployment: router on {endpoint}, mutual TLS, access control by role")
    return flags, router, {"endpoints": [endpoint], "zenoh_config": str(tmp / "operator.json5")}


def stop_router(router: subprocess.Popen | None) -> None:
    """Stop the secure deployment's router (if one was started): SIGTERM, SIGKILL after 10 s."""
    if router is not None:
        router.terminate()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()


def zenoh_file(args: argparse.Namespace) -> tuple[str, str] | None:
    """The user's Zenoh configuration file and how it was given (``--zenoh-config``, else ``$ZENOH_CONFIG``;
    never under ``--deploy secure``, which writes its own), or None."""
    if getattr(args, "zenoh_config", None):
        return args.zenoh_config, f"--zenoh-config {args.zenoh_config}"
    if args.deploy != "secure" and getattr(args, "router", None) is None and os.environ.get("ZENOH_CONFIG"):
        return os.environ["ZENOH_CONFIG"], f"ZENOH_CONFIG={os.environ['ZENOH_CONFIG']}"
    return None


def zenoh_error(exc: BaseException) -> str:
    """A zenoh error in one line: without its source location; a JSON5 syntax error as ``line L, column C: what``."""
    text = re.sub(r"Single\(([^)]*)\)", r"\1", str(exc).split(" at /")[0].strip())
    where = re.search(r"-->\s*(\d+):(\d+)", text) or re.search(r"line: (\d+), column: (\d+)", text)
    what = re.search(r'msg: "([^"]+)', text) or re.search(r"=\s*(.+)", text)
    if what is not None:
        return f"{f'line {where.group(1)}, column {where.group(2)}: ' if where else ''}{what.group(1).strip()}"
    return " ".join(text.split())


def _probe(conf, what: str) -> None:
    """Open and close a client session of ``conf`` (zenoh fails a client whose router refuses at once);
    ValueError naming ``what``."""
    import zenoh

    try:
        zenoh.open(conf).close()
    except zenoh.ZError as exc:
        raise ValueError(f"{what}: cannot open a zenoh session ({zenoh_error(exc)}); is the router up?") from None


def check_zenoh_flags(args: argparse.Namespace) -> None:
    """``--router`` and the user's Zenoh configuration (:func:`zenoh_file`) checked before anything starts: the
    flags do not conflict, the file parses, a client reaches its router (ValueError, one line)."""
    router, given = getattr(args, "router", None), getattr(args, "zenoh_config", None)
    if args.deploy == "secure" and (router is not None or given):
        raise ValueError(f"{'--router' if router is not None else '--zenoh-config'} is for the services' own "
                         "Zenoh; --deploy secure starts its own router with its own configurations: give one")
    if router is not None and given:
        raise ValueError("--router and --zenoh-config both say where the services connect: give one")
    if router is not None:
        from twinsync.transport.zenoh_session import SessionSettings

        return _probe(SessionSettings(mode="client", connect=[router]).to_config(), f"--router {router}")
    if (found := zenoh_file(args)) is None:
        return
    import zenoh

    path, what = found
    if not os.path.isfile(path):
        raise ValueError(f"{what}: no such file")
    try:
        conf = zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ValueError(f"{what}: not a zenoh configuration ({zenoh_error(exc)})") from None
    mode = json.loads(conf.get_json("mode")) or "peer"
    if mode == "client":
        return _probe(conf, what)
    listen = json.loads(conf.get_json("listen/endpoints"))
    listen = listen.get(mode, []) if isinstance(listen, dict) else listen
    if fixed := [ep for ep in listen if not ep.endswith(":0")]:
        raise ValueError(f"{what}: mode {mode} listens on {fixed[0]}, which the services cannot all listen on: "
                         "give mode client (every service a client of your router; or --router ENDPOINT), or port 0")


def user_zenoh(args: argparse.Namespace, tmp: Path, names) -> tuple[dict[str, list[str]], dict] | None:
    """The services' flags when the user says where Zenoh runs -- ``--router`` (a client configuration written in
    ``tmp``), or a configuration file (:func:`zenoh_file`), used alone, no mesh endpoints added -- and how a third
    party reaches the run (``endpoints``, and the file); None: the launcher's own mesh."""
    from twinsync.transport.zenoh_session import SessionSettings

    if getattr(args, "router", None) is not None:
        path = tmp / "router-client.json5"
        path.write_text(str(SessionSettings(mode="client", connect=[args.router]).to_config()))
        reach = {"endpoints": [args.router]}
    elif (found := zenoh_file(args)) is not None:
        import zenoh

        path = Path(found[0]).resolve()
        conf = zenoh.Config.from_file(str(path))
        reach = {"endpoints": json.loads(conf.get_json("connect/endpoints")), "zenoh_config": str(path)}
    else:
        return None
    return {name: ["--zenoh-config", str(path)] for name in names}, reach


def reach_line(reach: dict, namespace: str, plant: str, mesh: bool = False) -> str:
    """Where a third party subscribes to every stream of the run (``<ns>/<plant>/**``): the router, the user's
    file, or (``mesh``) each service's endpoint, a peer connected to all of them."""
    eps = " ".join(reach["endpoints"])
    keys = f"{namespace}/{plant}/**"
    if mesh:
        return (f"up: zenoh: a peer mesh; a subscriber to {keys} connects to every service: {eps} (or give --router "
                "ENDPOINT: one endpoint)")
    if not eps:
        return f"up: zenoh: as {reach['zenoh_config']} says; a subscriber to {keys} joins the same way"
    return f"up: zenoh: every service connects to {eps}; a subscriber to {keys} connects there"


def check_deploy_flags(args: argparse.Namespace) -> None:
    """``--live`` (its host known, its port free), ``--certs``, ``--router`` and the Zenoh configuration checked
    before anything starts (ValueError, one line)."""
    check_zenoh_flags(args)
    if args.live is not None:
        from twinsync.services.runtime.live_view import check_address

        check_address(args.live)
    if args.certs is not None:
        from twinsync.transport.deploy import missing_certs

        if args.deploy != "secure":
            raise ValueError("--certs is for --deploy secure")
        if missing := missing_certs(args.certs):
            raise ValueError(f"--certs {args.certs} lacks {', '.join(missing[:3])}"
                             f"{' ...' if len(missing) > 3 else ''} (make them with deploy/make-certs.sh DIR)")


def new_log(args: argparse.Namespace, default: Path) -> Path:
    """The run's log: ``--log`` (else ``default``) resolved and checked (:func:`output_file`); with ``--force`` an
    existing one and its segments are removed first (said in one line). ValueError (one line) otherwise."""
    from twinsync.logs.segment_paths import segments_of

    log = output_file(args.log or default, "log", force=args.force, segments=True)
    old = [p for p in segments_of(log) if p.exists()]
    if old:
        for p in old:
            p.unlink()
        ca.progress(f"up: --force: replaced {', '.join(map(str, old))}")
    return log

