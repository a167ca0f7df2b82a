"""Identify the twin's model: run the closed-loop identification experiment and fit a 2nd-order ARMAX by PEM.

Writes the model as JSON (load it with --model in other commands). The fit uses only the recorded input u
(rad) and measured position y (m). With --from LOG.mcap the fit uses a run log's /plant/uplink samples (u and
y in sample order) instead of running the experiment. A fit whose parameter uncertainty would cost the twin more
than identify.max_cost of its sync error (twinsync.scoring.model_cost) is refused (exit 2, naming the cost and the
experiment length that would do) unless --accept-uncertain (or identify.accept_uncertain): then it warns.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from twinsync.config import ConfigError
from twinsync.logs.mcap_log import LogError, LogScan
from twinsync.logs.run_log import TOPICS, RunMeta, SampleIndex
from twinsync.services.cli import args as ca
from twinsync.services.cli.run_args import add_config_arguments, config_from_args, output_file
from twinsync.sysid.model import IdentifiedModel

if TYPE_CHECKING:
    from twinsync.scoring.model_cost import ModelCost
from twinsync.wire.messages import TruthSample, UplinkSample

UPLINK = TOPICS[UplinkSample]
TRUTH = TOPICS[TruthSample]


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, named=("seed",), scenario=False)
    p.add_argument("--duration", type=ca.non_negative_float, default=None,
                   help="experiment length, s (default 300) [identify.duration_s]")
    p.add_argument("--from", dest="from_log", type=Path, default=None, metavar="LOG.mcap",
                   help="fit from a run log's /plant/uplink u and y instead of running the experiment")
    p.add_argument("-o", "--output", type=Path, default=Path("model.json"), help="model file to write (default "
                   "model.json; an existing file is kept unless --force)")
    p.add_argument("--force", action="store_true", help="overwrite an existing model file")
    p.add_argument("--accept-uncertain", action="store_true", default=None,
                   help="accept, with a warning, a fit whose uncertainty would cost the twin more than "
                        "identify.max_cost (default 10 %%) of its sync error [identify.accept_uncertain]")
    p.add_argument("--json", action="store_true", help="print the model summary as JSON")


class _Uplink(msgspec.Struct, gc=False):
    """What the fit reads of an uplink message (msgspec skips the other fields)."""

    k: SampleIndex
    u: float
    y: float


class _Truth(msgspec.Struct, gc=False):
    k: SampleIndex
    t: float
    off_beam: bool


def uplink_arrays(path: Path) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """(u, y, Ts, info) of a run log's /plant/uplink in sample order (a sample logged twice counts once, its first
    copy); LogError on a bad log. The log is streamed, each message decoded into a typed struct."""
    scan = LogScan(path, required_topics=(UPLINK,))
    decoders = {UPLINK: msgspec.json.Decoder(_Uplink)}
    if TRUTH in scan.schemas:
        decoders[TRUTH] = msgspec.json.Decoder(_Truth)
    got = scan.decoded(decoders)
    up = got[UPLINK]
    k = np.fromiter((m.k for m in up), dtype=np.int64, count=len(up))
    ks, first = np.unique(k, return_index=True)
    uy = np.array([(m.u, m.y) for m in up], dtype=float).reshape(-1, 2)[first]
    u, y = uy[:, 0].copy(), uy[:, 1].copy()
    meta = RunMeta.from_record(scan.metadata.get("run", {}))
    info: dict = {"samples_missing": int(ks[-1]) - int(ks[0]) + 1 - len(ks) if len(ks) else 0,
                  "duplicates": len(k) - len(ks)}
    if TRUTH in got:
        off = sorted((m.k, m.t) for m in got[TRUTH] if m.off_beam)
        info["samples_off_beam"] = len(off)
        info["first_off_beam_s"] = off[0][1] if off else None
    info["theta_max"] = meta.config.plant.theta_max
    info["config"] = meta.config
    info["true_acceleration_gain"] = meta.config.plant.acceleration_gain
    return u, y, meta.config.plant.Ts, info


def _fit_from_log(args: argparse.Namespace) -> tuple[IdentifiedModel, ModelCost, dict]:
    from twinsync.studies.identification import fit_checked  # scipy: imported when a fit runs

    if args.cfg_seed is not None or args.duration is not None or args.config is not None or args.set_keys:
        raise ca.UsageError("--from fits a recorded log; it cannot be combined with --seed, --duration, --config "
                            "or --set")
    try:
        u, y, Ts, info = uplink_arrays(args.from_log)
    except LogError as exc:
        raise ca.UsageError(str(exc)) from None
    try:
        model, _, cost = fit_checked(u, y, info.pop("config"), args.accept_uncertain)
    except ValueError as exc:
        raise ca.UsageError(f"{args.from_log}: {exc}") from None
    if info["samples_missing"]:
        ca.progress(f"warning: {info['samples_missing']} samples are missing from {UPLINK} in {args.from_log}; "
                    "the fit ran across the gaps")
    if not args.json:
        ca.progress(f"identified from {args.from_log}: {len(u)} samples of {UPLINK} (Ts {Ts:g} s)")
    sat = float(np.mean(np.abs(u) >= info.pop("theta_max"))) if len(u) else 0.0
    return model, cost, {"source": str(args.from_log), "saturation_fraction": sat, **info}


def run(args: argparse.Namespace) -> int:
    from twinsync.studies.identification import identification  # the simulation and the fit: imported when they run

    try:
        output_file(args.output, "model file", force=args.force,
                    inputs=(args.from_log,) if args.from_log is not None else ())
    except ValueError as exc:
        raise ca.UsageError(str(exc)) from None
    true = None
    if args.from_log is not None:
        model, cost, extra = _fit_from_log(args)
    else:
        try:
            cfg = config_from_args(args)
            if args.duration is not None:
                cfg = cfg.with_overrides({"identify.duration_s": args.duration})
        except ConfigError as exc:
            raise ca.UsageError(str(exc)) from None
        from twinsync.services.cli.progress import Progress

        n = cfg.identify.scenario().n_samples(cfg.plant.Ts)
        with Progress(f"identifying (seed {cfg.seed}, {cfg.identify.duration_s:g} s experiment)", total=n) as bar:
            try:
                model, trace, _, cost = identification(cfg, lambda done, total: bar.update(done, total),
                                                       args.accept_uncertain)
            except ValueError as exc:
                raise ca.UsageError(str(exc)) from None
            bar.update(n, status="fitted")
        extra = {"saturation_fraction": trace.saturation_fraction, **trace.beam}
        true = cfg.plant.acceleration_gain
    try:
        model.save(args.output)
    except OSError as exc:
        raise ca.UsageError(f"cannot write {args.output} ({exc.strerror or exc})") from None
    if true is None:
        true = extra.pop("true_acceleration_gain")
    summary = {"model": str(args.output), "acceleration_gain": model.acceleration_gain,
               "true_acceleration_gain": true, "gain_error": model.acceleration_gain / true - 1.0,
               "poles": [[float(p.real), float(p.imag)] for p in model.poles],  # [re, im] each
               "samples": model.n_samples, **extra,
               "expected_cost": cost.as_dict()}
    if not cost.ok:
        ca.progress(f"warning: identification accepted uncertain: {cost.summary()}")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        poles = ", ".join(f"{p.real:.5f}" + (f"{p.imag:+.5f}j" if abs(p.imag) >= 5e-6 else "") for p in model.poles)
        print(f"wrote {args.output}: acceleration gain {model.acceleration_gain:.4f} m/s^2/rad "
              f"(true linearisation {true:.4f}, {summary['gain_error']:+.2%}), poles {poles}")
        print(f"expected cost: {cost.summary()}")
    return 0
