"""Replay a recorded run into a twin of any architecture (or all of them) and compare.

The recorded plant stream is republished in place of the plant: the raw uplink (--stream uplink: a proxy
impairs it afresh, with any --delay/--loss/--seed) or the recorded proxied stream (--stream cloud: the
impairment is identical). The twin and evaluator run unchanged and write a new log naming its source.
lockstep replays as fast as possible; realtime keeps the recorded pace, --speed times faster.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from twinsync.config import ConfigError
from twinsync.logs.mcap_log import LogError, open_log
from twinsync.logs.run_log import REPLAY_STREAMS, RunMeta, reference_topic
from twinsync.services.cli import args as ca
from twinsync.services.cli.args import UsageError
from twinsync.services.cli.run_args import add_config_arguments, config_from_args, output_file, writable_dir
from twinsync.sysid.model import IdentifiedModel


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="a recorded run log")
    p.add_argument("--arch", type=ca.architectures, default=None, help=ca.arch_help("the recording's"))
    p.add_argument("--stream", choices=REPLAY_STREAMS, default="uplink",
                   help="uplink: impair afresh (default); cloud: replay the recorded proxied stream (lockstep logs)")
    p.add_argument("--speed", type=float, default=None,
                   help="realtime only: times the recorded pace (default 1); lockstep runs as fast as it can")
    add_config_arguments(p, named=("clock", "seed", "delay", "loss"), scenario=False)
    p.add_argument("--model", type=ca.model_file, default=None, help="model JSON (default: the recording's)")
    p.add_argument("--log", type=Path, default=None,
                   help="output log (one architecture) or folder (several); default "
                        "runs/replay-<name>-<arch>-<run id>.mcap; never an existing file, nor the recording")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="write comparison PNGs (the recording's twin and the replays) into DIR")
    p.add_argument("--force", action="store_true", help="replace the output logs if they exist")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")


def _plan(args: argparse.Namespace):
    """Everything checked before a service starts: (replay configuration, model, recorded meta, out logs)."""
    from twinsync.services.cli.commands.report import fleet_log

    args.cfg_clock = args.cfg_clock or "lockstep"  # a replay's default clock, whatever the recording's
    if args.file.is_file() and fleet_log(args.file):
        raise UsageError(f"{args.file} is a fleet's log: a fleet log cannot be replayed (yet); `twinsync report` "
                         "scores it")
    try:
        log = open_log(str(args.file), required_topics=("/twin",))  # its metadata: no message read
    except LogError as exc:
        raise UsageError(f"{exc}") from None
    try:
        meta = RunMeta.from_record(log.metadata.get("run", {}))
        reference_topic(meta, log.topics, args.file)  # (a run without truth: its uplink)
    except LogError as exc:
        raise UsageError(str(exc)) from None
    if "/plant/uplink" not in log.topics:
        raise UsageError(f"{args.file} has no /plant/uplink channel to replay")
    if args.stream == "cloud":
        if "/cloud" not in log.topics:
            raise UsageError(f"{args.file} has no /cloud channel; use --stream uplink")
        if meta.clock == "realtime":
            raise UsageError(f"{args.file} is a real-time run: its cloud stream has no ticks to replay in order; "
                             "use --stream uplink (the recorded uplink, impaired afresh)")
        if args.cfg_delay is not None or args.cfg_loss is not None or args.set_keys:
            raise UsageError("--stream cloud replays the recorded impairment; --delay, --loss and --set need "
                             "--stream uplink")
    try:
        cfg = config_from_args(args, base=meta.config)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if cfg.clock == "lockstep" and args.speed is not None:
        raise UsageError("--speed paces a realtime replay; lockstep replays as fast as it can (add --clock realtime)")
    speed = 1.0 if args.speed is None else args.speed
    if not speed > 0:
        raise UsageError(f"--speed must be > 0 (got {speed:g})")
    archs = args.arch or (ca.architecture(meta.arch or cfg.twin.arch),)
    model = args.model
    if model is None:
        try:
            model = IdentifiedModel.from_dict(json.loads(log.metadata["model"]["json"]))
        except (KeyError, ValueError):
            raise UsageError(f"{args.file} has no usable model metadata; pass --model") from None
    from twinsync.wire.auth import new_secret
    from twinsync.wire.run_start import run_id_for

    keys = [new_secret() for _ in archs]  # each replay its own run: its id is its secret's (in its log's name)
    try:
        if len(archs) > 1:
            if args.log is not None and args.log.suffix == ".mcap" and not args.log.is_dir():
                raise ValueError(f"--log {args.log}: {len(archs)} architectures write a log each, into a folder; "
                                 "give a folder (not a .mcap name), or one --arch")
            out_dir = writable_dir(args.log if args.log is not None else Path("runs"), "output folder")
            outs = [out_dir / f"replay-{args.file.stem}-{a}-{run_id_for(k)}.mcap"
                    for a, k in zip(archs, keys, strict=True)]
        else:
            outs = [args.log if args.log is not None
                    else Path("runs") / f"replay-{args.file.stem}-{archs[0]}-{run_id_for(keys[0])}.mcap"]
        outs = [output_file(out, "output log", force=args.force, inputs=(args.file,), segments=True) for out in outs]
        plots = None
        if args.plot is not None:
            from twinsync.services.cli.commands.report import plot_files

            plots = plot_files(args.plot, [args.file], cfg.digest(), archs, args.stream)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return cfg, model, speed, archs, outs, plots, keys


def run(args: argparse.Namespace) -> int:
    cfg, model, speed, archs, outs, plots, keys = _plan(args)
    from twinsync.logs.segment_paths import segments_of
    from twinsync.services.cli.progress import Progress
    from twinsync.services.runtime.launcher import Launcher, mesh_flags, run_all, service_commands
    from twinsync.wire.auth import write_secret
    from twinsync.wire.run_start import run_id_for

    for old in [p for out in outs for p in segments_of(out) if p.exists()]:  # (--force: checked in _plan)
        old.unlink()

    with tempfile.TemporaryDirectory(prefix="twinsync-replay-") as tmp:
        model_path = Path(tmp) / "model.json"
        model.save(model_path)
        for arch, out, key in zip(archs, outs, keys, strict=True):
            run_cfg = cfg.with_overrides({"twin.arch": arch})
            config_path = Path(tmp) / f"{arch}.toml"
            config_path.write_text(run_cfg.to_toml())
            roles = ("evaluator", "twin") + (("proxy",) if args.stream == "uplink" else ())
            mesh = mesh_flags([*roles, "replay"])
            secret, run_id = write_secret(Path(tmp) / f"{arch}.secret", key), run_id_for(key)
            commands = service_commands(config=config_path, model=model_path, log=out, source=str(args.file),
                                        services=roles, mesh=mesh, secret=secret, run_id=run_id, quiet=True)
            commands["replay"] = [sys.executable, "-m", "twinsync.services.single.replay", str(args.file), "--stream",
                                  args.stream, "--speed", str(speed), "--config", str(config_path), "--secret",
                                  str(secret), "--run-id", run_id, *mesh["replay"]]
            ca.progress(f"replay: {args.file} -> {arch} ({args.stream} stream, {run_cfg.clock}) -> {out}")
            stream = sys.stderr if args.json else sys.stdout
            with Progress(f"replay {arch}", total=run_cfg.n_samples, stream=stream) as progress:
                launcher = Launcher(out=stream, progress=progress)
                codes = run_all(commands, launcher=launcher)
            if codes is None:
                return launcher.signal_exit
            if any(c != 0 for c in codes.values()):
                ca.progress(f"replay: services failed: {ca.codes_text(codes)}")
                return 1
    from twinsync.services.cli.commands.report import show

    return show([args.file, *outs], args.json, plots, json_from=1, names=["recorded", *["replayed"] * len(outs)],
                title=f"{args.file} replayed ({args.stream} stream, clock {cfg.clock}) beside the recording's own twin")
