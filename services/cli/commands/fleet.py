"""``twinsync up --fleet N|FILE``: a fleet -- one plant process hosting N plants, one proxy, one twin process with N
twins, one evaluator writing one MCAP -- checked whole before anything starts (exit 2, one line), launched like
``twinsync up`` (free loopback ports, one configuration file and one fleet file for every service, prefixed logs,
the evaluator's live line), ending with the fleet's per-plant and fleet-wide table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from twinsync.config import ConfigError, RunConfig
from twinsync.fleet.spec import Fleet, fleet_of_size, load_fleet
from twinsync.services.cli import args as ca

FLEET_SERVICES = {"evaluator": "fleet.evaluator", "twin": "fleet.twin", "proxy": "fleet.proxy", "plant": "fleet.plant"}


def fleet_arg(text: str) -> str:
    """``--fleet``: a whole number >= 1, or a fleet file (checked later, with the configuration)."""
    if text.strip().lstrip("+-").isdigit():
        if int(text) < 1:
            raise argparse.ArgumentTypeError(f"must be a whole number >= 1 or a fleet file (got {text})")
    return text


def resolve_fleet(cfg: RunConfig, spec: str) -> Fleet:
    """The fleet of ``--fleet`` (a size, or a fleet file); ConfigError naming what is wrong."""
    s = spec.strip()
    if s.lstrip("+-").isdigit():
        return fleet_of_size(cfg, int(s))
    return load_fleet(cfg, s)


def service_names(fleet: Fleet, joins: int = 0) -> list[str]:
    """The launcher's names of a fleet's processes: plant, proxy, evaluator and ``twin``, or (sharded) one
    ``twin-t<j>`` per initial twin process and ``twin-j<j>`` per one that joins later."""
    from twinsync.services.fleet.shell import initial_workers

    if fleet.buckets is None:
        return list(FLEET_SERVICES)
    return ([s for s in FLEET_SERVICES if s != "twin"] + [f"twin-{w}" for w in initial_workers(fleet.twins)]
            + [f"twin-j{j}" for j in range(joins)])


def fleet_commands(*, fleet: Fleet, folder: Path, model: Path, log: Path, mesh: dict[str, list[str]] | None = None,
                   evaluator_json: bool = False, ready_timeout: float | None = None,
                   join_after: tuple[float | None, ...] = (), stall_timeout: float | None = None,
                   live: str | None = None, live_plants: str | None = None, live_wait: float | None = None,
                   run_id: str | None = None, secret: bytes | None = None) -> dict[str, list[str]]:
    """Each fleet service's argv: the fleet run's configuration, the fleet file and the run secret written in
    ``folder`` (:func:`~twinsync.services.runtime.launcher.run_secret`: ``secret``, default a new one), and the
    run's id; a sharded
    fleet's twin processes one each (``twin-t<j>``), and per ``join_after`` entry one more (``twin-j<j>``) that
    joins the run that many s after it starts (None: as soon as it is up; the caller starts it when it likes).
    ``live`` ([HOST:]PORT): the evaluator serves the run to Foxglove (``live_plants``: /fleet/live's plants;
    ``live_wait`` s: held until a viewer subscribes)."""
    from twinsync.services.fleet.twin import SHARD_LEASE_MS
    from twinsync.services.runtime.launcher import live_flags, mesh_flags, run_secret

    live_argv, ready_timeout = live_flags(live, live_wait, ready_timeout)

    names = service_names(fleet, len(join_after))
    mesh = mesh if mesh is not None else mesh_flags(names)
    config = Path(folder) / "fleet-run.toml"
    config.write_text(fleet.run.to_toml())
    fleet_file = Path(folder) / "fleet.toml"
    fleet_file.write_text(fleet.to_toml())
    run = ["--config", str(config), "--fleet", str(fleet_file), "--secret", str(run_secret(folder, secret))]
    run += ["--ready-timeout", str(ready_timeout)] if ready_timeout is not None else []
    run += ["--run-id", run_id] if run_id is not None else []
    stall = ["--stall-timeout", str(stall_timeout)] if stall_timeout is not None else []
    own = {"plant": [], "proxy": [], "twin": ["--model", str(model)],
           "evaluator": ["--model", str(model), "--log", str(log)] + (["--json"] if evaluator_json else []) + stall
           + live_argv
           + (["--live-plants", live_plants] if live is not None and live_plants is not None else [])}
    for name in names:
        if name.startswith("twin-"):
            w = name.removeprefix("twin-")
            own[name] = ["--model", str(model), "--worker", w, "--lease-ms", str(SHARD_LEASE_MS)]
            if w.startswith("j"):
                after = join_after[int(w[1:])]
                own[name] += ["--join"] + ([] if after is None else ["--join-after", str(after)])
    mod = {**FLEET_SERVICES, **{n: "fleet.twin" for n in names if n.startswith("twin-")}}
    return {s: [sys.executable, "-m", f"twinsync.services.{mod[s]}", *own[s], *run, *mesh[s]] for s in names}


def sharding_problem(fleet: Fleet) -> None:
    """ConfigError (one line) for a sharded fleet the twin processes cannot run (they need the vectorised core)."""
    from twinsync.fastpath import fast_paths, online_needs

    if (why := fast_paths(fleet.configs()).online_twin) is not None:
        raise ConfigError("fleet", f"a sharded fleet needs {online_needs()} (the vectorised twin core): {why}")


def add_shard_arguments(p: argparse.ArgumentParser) -> None:
    """``twinsync up --fleet``'s sharding flags."""
    from twinsync.fleet.spec import MAX_BUCKETS, MAX_TWINS

    p.add_argument("--twins", type=int, default=None, metavar="M",
                   help=f"--fleet: shard the twins over M twin processes (twinsync.fleet.shard; at most "
                        f"{MAX_TWINS})")
    p.add_argument("--buckets", type=int, default=None, metavar="G",
                   help=f"--fleet: shard buckets (default the fleet file's, else 16; at most {MAX_BUCKETS})")
    p.add_argument("--join-after", type=ca.non_negative_float, action="append", default=None, metavar="S",
                   help="--fleet: start one more twin process that joins the run S s after it is up (repeatable)")


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """``twinsync up --fleet --live``'s choice of plants (twinsync.fleet.live)."""
    from twinsync.fleet.live import DEFAULT_LIVE_PLANTS

    p.add_argument("--live-plants", default=None, metavar="ID,ID",
                   help=f"--fleet --live: the plants whose error /fleet/live carries besides the fleet-wide mean, max "
                        f"and worst plant (default the first {DEFAULT_LIVE_PLANTS})")


def default_log(fleet: Fleet, run_id: str) -> Path:
    """The fleet run's default log (the run id in it: its own)."""
    from twinsync.logs.segment_paths import default_fleet_log

    cfg = fleet.base
    return default_fleet_log(fleet.n, cfg.twin.arch, cfg.clock, run_id)


def run(args: argparse.Namespace, cfg: RunConfig, run_id: str, secret: bytes | None = None) -> int:
    """``twinsync up --fleet``: ``cfg`` is the resolved run configuration; ``run_id`` the run's id, that of
    ``secret`` (:func:`twinsync.wire.run_start.run_id_for`)."""
    from twinsync.services.cli.progress import Progress
    from twinsync.services.cli.system import (
        check_deploy_flags,
        new_log,
        resolve_model,
        secure,
        stop_router,
        user_zenoh,
    )
    from twinsync.services.runtime.launcher import Launcher, run_all
    from twinsync.services.runtime.shell import INCOMPLETE_EXIT

    try:
        check_deploy_flags(args)
        fleet = resolve_fleet(cfg, args.fleet)
        if args.live_plants is not None:
            from twinsync.fleet.live import selected_plants

            if args.live is None:
                raise ValueError("--live-plants is for --live")
            selected_plants(fleet.ids, args.live_plants)
        if args.twins is not None or args.buckets is not None or args.join_after:
            fleet = fleet.sharded(args.buckets, 1 if args.twins is None else args.twins)
        if fleet.buckets is not None:
            sharding_problem(fleet)
        if (cap := fleet.capacity(len(os.sched_getaffinity(0)))) is not None:
            if cap[0] and not args.force:
                raise ValueError(f"{cap[1]}: fewer plants, a longer Ts, or --force to run anyway")
            ca.progress(f"warning: {cap[1]}{' (--force: run anyway)' if cap[0] else ''}")
        log = new_log(args, default_log(fleet, run_id))
    except (ConfigError, ValueError) as exc:
        raise ca.UsageError(str(exc)) from None
    model, model_path = resolve_model(cfg, args.model)
    join_after = tuple(args.join_after or ())
    with tempfile.TemporaryDirectory(prefix="twinsync-fleet-") as tmp:
        if model_path is None:
            model_path = Path(tmp) / "model.json"
            model.save(model_path)
        router = mesh = None
        try:
            names = service_names(fleet, len(join_after))
            if args.deploy == "secure":  # the fleet's keys under the fleet's access control (twinsync.transport.deploy)
                mesh, router, _ = secure(fleet.run, Path(tmp), args.certs, names, layout="fleet")
            elif (own := user_zenoh(args, Path(tmp), names)) is not None:  # the user's router or Zenoh file
                mesh = own[0]
            commands = fleet_commands(fleet=fleet, folder=Path(tmp), model=model_path, log=log, mesh=mesh,
                                      evaluator_json=args.json, join_after=join_after, live=args.live,
                                      live_plants=args.live_plants, live_wait=args.live_wait, run_id=run_id,
                                      secret=secret)
            ca.progress(f"up: run {run_id}: fleet of {fleet.n} plants ({fleet.ids[0]}..{fleet.ids[-1]}), "
                        f"{cfg.twin.arch} twins, clock {cfg.clock}, {cfg.summary()}; log {log}")
            out = sys.stderr if args.json else sys.stdout
            with Progress("samples", total=cfg.n_samples, stream=out) as progress:
                launcher = Launcher(out=out, progress=progress)
                codes = run_all(commands, args.timeout, launcher=launcher)
        finally:
            stop_router(router)
    if codes is None:
        ca.progress(f"up: stopped; the log was finished on shutdown: {log}")
        return launcher.signal_exit
    if launcher.timed_out:
        ca.progress(f"up: timed out after {args.timeout:g} s; the fleet's log: {log}")
        return INCOMPLETE_EXIT
    if (code := ca.failed_services_exit(codes, log, "fleet run")) is not None:
        return code
    ca.progress(f"up: done; MCAP log {log}")
    if args.json:
        if (summary := log_summary(log)) is not None:
            print(json.dumps(summary, indent=2))
    return 0


def log_summary(path: Path) -> dict | None:
    """The ``summary`` metadata record of a fleet's MCAP log (its result), read without the messages."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "summary":
                return json.loads(m.metadata["json"])
    return None
