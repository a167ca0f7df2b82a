"""Run the whole system: plant, proxy, twin and evaluator as separate processes over Zenoh.

Resolves the run configuration (--config, flags), checks everything before launching (exit 2, one line),
takes the identified model from the cache (identifying once per configuration) or --model, picks free
loopback ports, passes one configuration file and one run secret (made for this run: every message carries its MAC)
to every service, shows the evaluator's live line, and at the end prints the evaluator's table and the MCAP path.
Ctrl-C / SIGTERM stop everything cleanly.

Every run has an id (12 hex characters of its secret's run, twinsync.wire.run_start.run_id_for), given to every
service and carried in the start message, the log's metadata and every message's MAC; the default log and the
control file (``twinsync net``) have it in their names, so two runs never share either. The log path is resolved
(``..``, symbolic links) and an existing file is refused (one line, exit 2) unless --force. Exit 3: the run is
incomplete (--timeout ended it, a service left down, or the evaluator could not write its log).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from twinsync.config import ConfigError
from twinsync.errors import require_extra
from twinsync.services.cli import args as ca
from twinsync.services.cli.run_args import add_config_arguments, config_from_args
from twinsync.services.cli.system import (
    check_deploy_flags,
    new_log,
    reach_line,
    resolve_model,
    secure,
    stop_router,
    user_zenoh,
)
from twinsync.services.runtime.launcher import MAX_RESTARTS, RESTART_PEER_GRACE_S, RESTART_POLICIES

LIVE_WAIT_S = 300.0  # --live-wait's default hold for a viewer, s


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--model", type=ca.model_file, default=None,
                   help="identified model JSON (default: identified once per configuration and cached: twinsync "
                        "cache)")
    p.add_argument("--log", type=Path, default=None,
                   help="MCAP path (default runs/<time>-<arch>-<clock>-seed<seed>-<run id>.mcap); never an "
                        "existing file")
    p.add_argument("--force", action="store_true", help="replace --log (and its segments) if it exists; --fleet: "
                   "run a fleet the host is estimated not to serve in real time")
    p.add_argument("--json", action="store_true", help="print the run's result (with its log path) as JSON on stdout")
    p.add_argument("--timeout", type=ca.non_negative_float, default=None,
                   help="give up after this many s (exit 3; what was scored by then is said)")
    p.add_argument("--restart", choices=RESTART_POLICIES, default="on-failure",
                   help="on-failure (default): restart a cloud service (proxy, twin, evaluator) that dies, with the "
                        "same flags, after a short back-off; never: leave it down (said once). The plant is never "
                        "stopped for a cloud service; a dead plant ends the run")
    p.add_argument("--max-restarts", type=ca.non_negative_int, default=MAX_RESTARTS,
                   help=f"restarts per cloud service at most (default {MAX_RESTARTS})")
    p.add_argument("--deploy", choices=("mesh", "secure"), default="mesh",
                   help="mesh (default): peers on loopback, a full mesh; secure: every service a client of one Zenoh "
                        "router over mutual TLS, with access control by role (twinsync.transport.deploy)")
    p.add_argument("--router", default=None, metavar="ENDPOINT",
                   help="run every service as a client of your Zenoh router, e.g. tcp/127.0.0.1:7447 (checked before "
                        "launch)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="every service's Zenoh configuration (JSON5; default $ZENOH_CONFIG): its endpoints, not the "
                        "launcher's mesh (a peer's listen port must be 0: four services use it)")
    p.add_argument("--certs", type=Path, default=None, metavar="DIR",
                   help="--deploy secure: the CA and role certificates (deploy/make-certs.sh DIR); default: fresh "
                        "ones for this run")
    p.add_argument("--live", nargs="?", const="8765", default=None, metavar="[HOST:]PORT",
                   help="watch it live in the Foxglove app: the evaluator serves every channel on a Foxglove "
                        "WebSocket (default 127.0.0.1:%(const)s; layout deploy/foxglove/twinsync.json); a fleet's also "
                        "/fleet/live (fleet-wide and a few plants' error: --live-plants)")
    p.add_argument("--live-wait", nargs="?", type=ca.non_negative_float, const=LIVE_WAIT_S, default=None, metavar="S",
                   help="--live (implied, on its default port), and the run starts only once a viewer has "
                        "subscribed: after S s without one (default %(const)g) it starts anyway; Ctrl-C stops")
    p.add_argument("--plant-opcua", default=None, metavar="ENDPOINT",
                   help="serve the simulated plant as an OPC UA server too (u, y, r, rdot, setpoint, off_beam with "
                        "units, k, state; e.g. opc.tcp://127.0.0.1:4840/twinsync/): a SCADA client or `twinsync edge "
                        "opcua` reads it; the plant starts once it is up")
    p.add_argument("--opcua-certs", type=Path, default=None, metavar="DIR",
                   help="--plant-opcua with Basic256Sha256 sign-and-encrypt only: DIR/plant-opcua.der and its key, "
                        "trusting DIR/edge.der alone (`twinsync deploy init` makes them in opcua/; --deploy secure: "
                        "required, default the opcua/ beside --certs)")
    from twinsync.services.cli.commands.fleet import fleet_arg

    p.add_argument("--fleet", type=fleet_arg, default=None, metavar="N|FILE",
                   help="a fleet: N plants (ids p0.., seeds seed+i) or a fleet file, in one plant, proxy, twin and "
                        "evaluator process each (twinsync.fleet.spec)")
    from twinsync.services.cli.commands.fleet import add_live_arguments, add_shard_arguments

    add_shard_arguments(p)
    add_live_arguments(p)


def run(args: argparse.Namespace, edge: str | None = None) -> int:
    """``edge``: the plant's role is an edge's (``opcua``: :mod:`twinsync.services.edge.opcua`), probed first."""
    if args.plant_opcua is not None or edge is not None:
        require_extra("asyncua", "opcua", "twinsync edge opcua" if edge else "twinsync up --plant-opcua")
    if (args.plant_opcua is not None or edge is not None) and args.fleet is not None:
        raise ca.UsageError("an OPC UA plant or edge runs one plant (not --fleet)")
    if args.live_wait is not None and args.live is None:
        args.live = "8765"
    if args.live is not None:  # before anything is made or started
        require_extra("websockets", "live", "twinsync up --live")
    if args.fleet is None and (args.twins is not None or args.buckets is not None or args.join_after):
        raise ca.UsageError("--twins, --buckets and --join-after shard a fleet: give --fleet N|FILE")
    if args.fleet is None and args.live_plants is not None:
        raise ca.UsageError("--live-plants picks a fleet's plants for --live: give --fleet N|FILE")
    from twinsync.wire.auth import new_secret
    from twinsync.wire.run_start import run_id_for

    secret_bytes = new_secret()  # the run's: its id is the secret's (the log's run and the messages' are one)
    run_id = run_id_for(secret_bytes)
    if args.fleet is not None:
        from twinsync.services.cli.commands import fleet as cmd_fleet

        try:
            cfg = config_from_args(args)
        except (ConfigError, ValueError) as exc:
            raise ca.UsageError(str(exc)) from None
        return cmd_fleet.run(args, cfg, run_id, secret_bytes)
    try:
        cfg = config_from_args(args)
        from twinsync.transport.scheduling import check as check_scheduling

        if (why := check_scheduling(cfg)) is not None:  # real time: [realtime] permitted here, before launching
            raise ValueError(why)
        check_deploy_flags(args)
        from twinsync.logs.segment_paths import default_log

        log = new_log(args, default_log(cfg.twin.arch, cfg.clock, cfg.seed, run_id))
    except (ConfigError, ValueError) as exc:
        raise ca.UsageError(str(exc)) from None
    opcua_certs = _secure_opcua(args, cfg, edge)
    if edge is not None:
        _probe_edge(cfg)
    from twinsync.services.cli.commands.net import control_file
    from twinsync.services.cli.progress import Progress
    from twinsync.services.runtime.launcher import (
        SERVICES,
        Launcher,
        listen_endpoint,
        mesh_flags,
        run_all,
        run_secret,
        service_commands,
    )
    model, model_path = resolve_model(cfg, args.model)
    with tempfile.TemporaryDirectory(prefix="twinsync-run-") as tmp:
        config_path = Path(tmp) / "run.toml"
        config_path.write_text(cfg.to_toml())
        secret = run_secret(Path(tmp), secret_bytes)  # this run's own, in its private folder: every service reads it
        if model_path is None:
            model_path = Path(tmp) / "model.json"
            model.save(model_path)
        router, own = None, None
        if args.deploy == "secure":
            mesh, router, reach = secure(cfg, Path(tmp), args.certs)
        elif (own := user_zenoh(args, Path(tmp), SERVICES)) is not None:
            mesh, reach = own
        else:
            mesh = mesh_flags(list(SERVICES))
            reach = {"endpoints": [listen_endpoint(mesh["proxy"])]}
        commands = service_commands(config=config_path, model=model_path, log=log, mesh=mesh, live=args.live,
                                    live_wait=args.live_wait, secret=secret,
                                    peer_grace=RESTART_PEER_GRACE_S if args.restart == "on-failure" else None,
                                    run_id=run_id)
        meshed = own is None and router is None
        _opcua_commands(commands, args.plant_opcua, edge, ["--connect", listen_endpoint(mesh["plant"])] if meshed
                        else mesh["plant"], opcua_certs)
        control = control_file(log.parent, cfg.namespace, cfg.plant_id, run_id)
        control.write_text(json.dumps({**reach, "namespace": cfg.namespace, "plant": cfg.plant_id, "log": str(log),
                                       "secret": str(secret), "run_id": run_id, "pid": os.getpid()}))
        how = (f"--connect {reach['endpoints'][0]}" if "zenoh_config" not in reach
               else f"--zenoh-config {reach['zenoh_config']}")
        ca.progress(f"up: run {run_id}: {cfg.twin.arch} twin, clock {cfg.clock}, {cfg.summary()}; log {log}; "
                    f"link control: twinsync net get {how}")
        ca.progress(reach_line({"endpoints": [listen_endpoint(mesh[s]) for s in SERVICES]} if meshed else reach,
                               cfg.namespace, cfg.plant_id, mesh=meshed))
        out = sys.stderr if args.json else sys.stdout  # --json: stdout holds only the result
        try:
            with Progress("samples", total=cfg.n_samples, stream=out) as progress:
                launcher = Launcher(out=out, progress=progress, restart=args.restart, max_restarts=args.max_restarts)
                codes = run_all(commands, args.timeout, launcher=launcher)
        finally:
            control.unlink(missing_ok=True)
            stop_router(router)
    return _outcome(args, cfg, log, codes, launcher)


def _secure_opcua(args: argparse.Namespace, cfg, edge: str | None) -> Path | None:
    """The OPC UA server's certificates folder (``--opcua-certs``; under ``--deploy secure`` else the ``opcua/``
    beside ``--certs``, as ``twinsync deploy init`` writes it); a secure deployment's OPC UA without security
    refused (UsageError, one line): it is secure end to end."""
    certs = args.opcua_certs
    if certs is None and args.deploy == "secure" and args.certs is not None and (args.certs.parent / "opcua").is_dir():
        certs = args.certs.parent / "opcua"
    if args.plant_opcua is not None and certs is not None and (missing := [
            f for f in OPCUA_FILES if not (certs / f).is_file()]):
        raise ca.UsageError(f"OPC UA certificates: {certs} lacks {', '.join(missing)} (twinsync deploy init makes "
                            "them)")
    if args.deploy != "secure":
        return certs
    if args.plant_opcua is not None and certs is None:
        raise ca.UsageError("--deploy secure is secure end to end: --plant-opcua serves Basic256Sha256 only, so give "
                            "--opcua-certs DIR (or --certs DEPLOY/certs beside DEPLOY/opcua: twinsync deploy init)")
    if edge is not None and cfg.edge is not None and cfg.edge.opcua.security == "None":
        raise ca.UsageError("--deploy secure is secure end to end: [edge.opcua] security = \"None\" is refused "
                            "(give Basic256Sha256 and the certificates)")
    return certs


def _probe_edge(cfg) -> None:
    """The edge's server, probed before anything starts (:func:`twinsync.services.edge.opcua.probe`)."""
    from twinsync.errors import BadInput

    if cfg.edge is None:
        raise ca.UsageError("the run's configuration has no [edge.opcua] section (--config FILE with one)")
    from twinsync.services.edge.opcua import probe

    try:
        probe(cfg.edge.opcua)
    except BadInput as exc:
        raise ca.UsageError(str(exc)) from None
    if not cfg.edge.opcua.has_truth:
        ca.progress("edge: the server has u and y alone (no truth nodes): the twin is scored against the measured y")


OPCUA_FILES = ("plant-opcua.der", "plant-opcua-key.pem", "edge.der")  # the server's certificate, key, trust list
ZENOH_FLAGS = ("--listen", "--connect", "--zenoh-config")  # a service's Zenoh flags, each with one value


def _opcua_commands(commands: dict[str, list[str]], plant_opcua: str | None, edge: str | None,
                    zenoh: list[str], certs: Path | None = None) -> None:
    """The plant's command made the edge's (``edge``), and the OPC UA server's added beside the plant
    (``plant_opcua``: its endpoint; ``certs``: the folder of its certificates, else none: no security), on Zenoh by
    ``zenoh`` (its flags: the plant's peer to connect to, or the user's configuration); the plant then waits for it
    too."""
    plant = commands["plant"]
    if edge is not None:
        plant[2] = f"twinsync.services.edge.{edge}"
    if plant_opcua is not None:
        args = plant[3:]
        run = [a for i, a in enumerate(args) if a not in ZENOH_FLAGS and (i == 0 or args[i - 1] not in ZENOH_FLAGS)]
        flags = ("--certificate", "--private-key", "--trust")
        secure = [a for flag, f in zip(flags, OPCUA_FILES, strict=True) for a in (flag, str(certs / f))] if certs \
            else []
        commands["opcua"] = [*plant[:2], "twinsync.services.edge.plant_server", "--endpoint", plant_opcua, *run,
                             *secure, *zenoh]
        plant += ["--wait-also", "opcua"]


def _outcome(args: argparse.Namespace, cfg, log: Path, codes: dict[str, int] | None, launcher) -> int:
    """The exit code of a finished single-plant run (said in a line), and with --json its result on stdout."""
    from twinsync.services.runtime.shell import INCOMPLETE_EXIT

    if codes is None:
        ca.progress(f"up: stopped; the log was finished on shutdown: {log}" if log.exists()
                    else "up: stopped before anything was logged (no log is left)")
        return launcher.signal_exit
    if launcher.log_failure is not None:
        ca.progress(f"up: the run ended early: {launcher.log_failure.split('error: ', 1)[-1]}")
        return INCOMPLETE_EXIT
    if launcher.timed_out:
        ca.progress(f"up: timed out after {args.timeout:g} s: {scored_line(log, cfg.n_samples)}")
        return INCOMPLETE_EXIT
    restarted = {n: c.restarts for n, c in launcher.children.items() if c.restarts}
    if restarted:
        segs = (f"; the evaluator's log is in segments: `twinsync report {log}` stitches them"
                if "evaluator" in restarted else "")
        ca.progress(f"up: restarted: {', '.join(f'{n} {k}x' for n, k in restarted.items())}{segs}")
    plant_code = codes.get("plant")
    if launcher.left_down and plant_code in (0, INCOMPLETE_EXIT):
        down = ", ".join(f"{n} ({c})" for n, c in launcher.left_down.items())
        ca.progress(f"up: the run is incomplete: left down: {down}; the plant completed its samples")
        return INCOMPLETE_EXIT
    if (code := ca.failed_services_exit(codes, log)) is not None:
        return code
    ca.progress(f"up: done; MCAP log {log} (open it in Foxglove, or `twinsync report {log}`)")
    if args.json:
        from twinsync.logs.run_log import load_run
        from twinsync.scoring.result import to_json

        result = load_run(log).result()
        result["log"] = str(log)
        print(json.dumps(to_json(result), indent=2, allow_nan=False))
    return 0


def scored_line(log: Path, n: int) -> str:
    """How much of a run stopped early its log holds: ``"270 of 5000 samples scored in LOG"`` (its segments
    stitched), or why it cannot say."""
    from twinsync.logs.mcap_log import LogError
    from twinsync.logs.segments import load_stitched

    try:
        run, _ = load_stitched(log)
    except (LogError, OSError) as exc:
        return f"nothing scored ({exc})"
    return f"{len(run.k)} of {n} samples scored in {log} (`twinsync report {log}`)"
