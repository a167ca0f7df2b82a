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
from pathlib import Path

from common.mcap_log import LogError, read_log
from common.run_log import REQUIRED_TOPICS, RunMeta
from common.sysid import IdentifiedModel
from services import cli_args as ca
from services.cli_args import UsageError
from services.launcher import mesh_flags, run_all, service_commands
from services.replay import STREAMS
from services.run_args import CLOCKS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="a recorded run log")
    p.add_argument("--arch", type=ca.architectures, default=None,
                   help="architecture(s): a name, a comma list or 'all' (default: the recording's)")
    p.add_argument("--stream", choices=STREAMS, default="uplink",
                   help="uplink: impair afresh (default); cloud: replay the recorded proxied stream")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (default) or realtime")
    p.add_argument("--speed", type=float, default=1.0, help="realtime: times the recorded pace (default 1)")
    p.add_argument("--seed", type=ca.non_negative_int, default=None, help="proxy seed (default: the recording's)")
    p.add_argument("--delay", type=ca.non_negative_float, default=None, help="uplink delay, s (default: recording's)")
    p.add_argument("--loss", type=ca.probability, default=None, help="uplink loss (default: the recording's)")
    p.add_argument("--model", type=ca.model_file, default=None, help="model JSON (default: the recording's)")
    p.add_argument("--log", type=Path, default=None,
                   help="output log (one architecture) or folder (several); default runs/replay-<name>-<arch>.mcap")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write comparison PNGs into DIR")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")


def run(args: argparse.Namespace) -> int:
    if not args.speed > 0:
        raise UsageError(f"--speed must be > 0 (got {args.speed:g})")
    try:
        log = read_log(str(args.file), required_topics=REQUIRED_TOPICS)
    except LogError as exc:
        raise UsageError(f"{exc}") from None
    meta = RunMeta.from_record(log.metadata.get("run", {}))
    if args.stream == "cloud" and "/cloud" not in log.topics:
        raise UsageError(f"{args.file} has no /cloud channel; use --stream uplink")
    if "/plant/uplink" not in log.topics:
        raise UsageError(f"{args.file} has no /plant/uplink channel to replay")
    archs = args.arch or (ca.architecture(meta.arch),)
    model = args.model
    if model is None:
        try:
            model = IdentifiedModel.from_dict(json.loads(log.metadata["model"]["json"]))
        except (KeyError, ValueError):
            raise UsageError(f"{args.file} has no usable model metadata; pass --model") from None
    out_dir = args.log if args.log is not None and len(archs) > 1 else Path("runs")
    out_dir.mkdir(parents=True, exist_ok=True)
    model_path = out_dir / f"replay-{args.file.stem}.model.json"
    model.save(model_path)
    seed = meta.seed if args.seed is None else args.seed
    delay = meta.delay_s if args.delay is None else args.delay
    loss = meta.loss if args.loss is None else args.loss
    logs = []
    for arch in archs:
        out = args.log if args.log is not None and len(archs) == 1 else out_dir / f"replay-{args.file.stem}-{arch}.mcap"
        logs.append(out)
        roles = ("evaluator", "twin") + (("proxy",) if args.stream == "uplink" else ())
        mesh = mesh_flags([*roles, "replay"])
        commands = service_commands(arch=arch, clock=args.clock, seed=seed, model=model_path, log=out,
                                    namespace=meta.namespace, scenario=meta.scenario, delay=delay, loss=loss,
                                    source=str(args.file), services=roles, mesh=mesh)
        commands["replay"] = [sys.executable, "-m", "services.replay", str(args.file), "--stream", args.stream,
                              "--clock", args.clock, "--speed", str(args.speed), "--namespace", meta.namespace,
                              *mesh["replay"]]
        print(f"replay: {args.file} -> {arch} ({args.stream} stream, {args.clock}) -> {out}", file=sys.stderr,
              flush=True)
        codes = run_all(commands, out=sys.stderr if args.json else None)
        if codes is None:
            return 130
        if any(c != 0 for c in codes.values()):
            print(f"replay: services failed: {codes}", file=sys.stderr)
            return 1
    from services.cli import main as cli_main

    report = ["report", *map(str, logs)] + (["--json"] if args.json else []) + (
        ["--plot", str(args.plot)] if args.plot else [])
    return cli_main(report)
