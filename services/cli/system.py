"""What ``twinsync up`` and ``twinsync up --fleet`` share: the model they run with, the checks of the deployment
flags, and the secure deployment (certificates, Zenoh configurations, the router)."""

from __future__ import annotations

import argparse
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


def check_deploy_flags(args: argparse.Namespace) -> None:
    """``--live`` (its host known, its port free) and ``--certs`` checked before anything starts (ValueError, one
    line)."""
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

