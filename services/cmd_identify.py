"""Identify the twin's model: run the closed-loop identification experiment and fit a 2nd-order ARMAX by PEM.

Writes the model as JSON (load it with --model in other commands). The fit uses only the recorded input u
(rad) and measured position y (m).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common.experiment import identify
from common.plant import BallBeamParams
from services import cli_args as ca


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=ca.non_negative_int, default=0, help="seed of the experiment (default 0)")
    p.add_argument("--duration", type=ca.non_negative_float, default=300.0, help="experiment length, s (default 300)")
    p.add_argument("-o", "--output", type=Path, default=Path("model.json"), help="model file to write")
    p.add_argument("--json", action="store_true", help="print the model summary as JSON")


def run(args: argparse.Namespace) -> int:
    if args.duration < 30:
        from services.cli import UsageError

        raise UsageError(f"twinsync identify: --duration must be >= 30 s (got {args.duration:g})")
    if not args.json:
        ca.progress(f"identifying: {args.duration:g} s closed-loop experiment (steps + PRBS dither), seed {args.seed}")
    model, trace = identify(args.seed, duration_s=args.duration)
    model.save(args.output)
    true = BallBeamParams().acceleration_gain
    summary = {"model": str(args.output), "acceleration_gain": model.acceleration_gain,
               "true_acceleration_gain": true, "gain_error": model.acceleration_gain / true - 1.0,
               "poles": [str(p) for p in model.poles], "samples": model.n_samples,
               "saturation_fraction": trace.saturation_fraction, **trace.beam}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"wrote {args.output}: acceleration gain {model.acceleration_gain:.4f} m/s^2/rad "
              f"(true linearisation {true:.4f}, {summary['gain_error']:+.2%}), poles {', '.join(summary['poles'])}")
    return 0
