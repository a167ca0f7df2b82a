"""Identify the twin's model: run the closed-loop identification experiment and fit a 2nd-order ARMAX by PEM.

Writes the model as JSON (load it with --model in other commands). The fit uses only the recorded input u
(rad) and measured position y (m). With --from LOG.mcap the fit uses a run log's /plant/uplink samples (u and
y in sample order) instead of running the experiment.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.experiment import identify
from common.mcap_log import LogError, read_log
from common.plant import BallBeamParams
from common.run_log import TOPICS, RunMeta
from common.sysid import IdentifiedModel, fit_armax
from common.wire import TruthSample, UplinkSample
from services import cli_args as ca

UPLINK = TOPICS[UplinkSample]
TRUTH = TOPICS[TruthSample]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=ca.non_negative_int, default=None, help="seed of the experiment (default 0)")
    p.add_argument("--duration", type=ca.non_negative_float, default=None,
                   help="experiment length, s (default 300)")
    p.add_argument("--from", dest="from_log", type=Path, default=None, metavar="LOG.mcap",
                   help="fit from a run log's /plant/uplink u and y instead of running the experiment")
    p.add_argument("-o", "--output", type=Path, default=Path("model.json"), help="model file to write")
    p.add_argument("--json", action="store_true", help="print the model summary as JSON")


def uplink_arrays(path: Path) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """(u, y, Ts, info) of a run log's /plant/uplink in sample order; LogError on a bad log."""
    log = read_log(path, required_topics=(UPLINK,))
    by_k: dict[int, tuple[float, float]] = {}
    dups = 0
    for _, _, o in log.messages(UPLINK):
        try:
            k, u, y = o["k"], o["u"], o["y"]
        except (KeyError, TypeError):
            raise LogError(f"{path}: a {UPLINK} message lacks k, u or y") from None
        if type(k) is not int or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (u, y)):
            raise LogError(f"{path}: a {UPLINK} message has a non-numeric k, u or y")
        if k in by_k:
            dups += 1
            continue
        by_k[k] = (float(u), float(y))
    ks = sorted(by_k)
    u = np.array([by_k[k][0] for k in ks])
    y = np.array([by_k[k][1] for k in ks])
    meta = RunMeta.from_record(log.metadata.get("run", {}))
    if not meta.Ts > 0:
        raise LogError(f"{path}: bad sample period Ts={meta.Ts} in the run metadata")
    info: dict = {"samples_missing": (ks[-1] - ks[0] + 1 - len(ks)) if ks else 0, "duplicates": dups}
    if TRUTH in log.topics:
        try:
            off = sorted((o["k"], o["t"]) for _, _, o in log.messages(TRUTH) if o["off_beam"])
        except (KeyError, TypeError):
            raise LogError(f"{path}: a {TRUTH} message lacks k, t or off_beam") from None
        info["samples_off_beam"] = len(off)
        info["first_off_beam_s"] = off[0][1] if off else None
    return u, y, meta.Ts, info


def _fit_from_log(args: argparse.Namespace) -> tuple[IdentifiedModel, dict]:
    if args.seed is not None or args.duration is not None:
        raise ca.UsageError("--from fits a recorded log; it cannot be combined with --seed or --duration")
    try:
        u, y, Ts, info = uplink_arrays(args.from_log)
    except LogError as exc:
        raise ca.UsageError(str(exc)) from None
    try:
        model = fit_armax(u, y, Ts)
    except ValueError as exc:
        raise ca.UsageError(f"{args.from_log}: {exc}") from None
    if info["samples_missing"]:
        ca.progress(f"warning: {info['samples_missing']} samples are missing from {UPLINK} in {args.from_log}; "
                    "the fit ran across the gaps")
    if not args.json:
        ca.progress(f"identified from {args.from_log}: {len(u)} samples of {UPLINK} (Ts {Ts:g} s)")
    theta_max = BallBeamParams().theta_max
    sat = float(np.mean(np.abs(u) >= theta_max)) if len(u) else 0.0
    return model, {"source": str(args.from_log), "saturation_fraction": sat, **info}


def run(args: argparse.Namespace) -> int:
    if args.from_log is not None:
        model, extra = _fit_from_log(args)
    else:
        seed = 0 if args.seed is None else args.seed
        duration = 300.0 if args.duration is None else args.duration
        if duration < 30:
            raise ca.UsageError(f"--duration must be >= 30 s (got {duration:g})")
        if not args.json:
            ca.progress(f"identifying: {duration:g} s closed-loop experiment (steps + PRBS dither), seed {seed}")
        model, trace = identify(seed, duration_s=duration)
        extra = {"saturation_fraction": trace.saturation_fraction, **trace.beam}
    try:
        model.save(args.output)
    except OSError as exc:
        raise ca.UsageError(f"cannot write {args.output} ({exc.strerror or exc})") from None
    true = BallBeamParams().acceleration_gain
    summary = {"model": str(args.output), "acceleration_gain": model.acceleration_gain,
               "true_acceleration_gain": true, "gain_error": model.acceleration_gain / true - 1.0,
               "poles": [str(p) for p in model.poles], "samples": model.n_samples, **extra}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"wrote {args.output}: acceleration gain {model.acceleration_gain:.4f} m/s^2/rad "
              f"(true linearisation {true:.4f}, {summary['gain_error']:+.2%}), poles {', '.join(summary['poles'])}")
    return 0
