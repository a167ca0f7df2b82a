"""Identification over seeds: ``twinsync.studies.identification.identify`` (300 s closed-loop experiment + checked ARMAX
PEM fit) for each seed, one row per seed.

Columns: the identified acceleration gain (m/s^2/rad) and its error against the true linearisation (-0.2100),
the gain's standard error (PEM information matrix) relative to the gain, the data's own double-integrator fit,
the validation fit (one-step NRMSE on the last 30 % of a model fitted on the first 70 %) and variance ratio,
the share of samples with the ball off the beam, the fit's time (s; the fit alone, re-run on the recorded
u and y, which also checks it is deterministic) and, if refused, the reason. A refused fit's figures are those
of the model that was refused (if it got as far as fitting). Summary: RMS and worst gain error of the accepted
fits, and how many were refused. A script, not a test: no assertions.

    .venv/bin/python bench/sysid_seeds.py [--seeds 0-29] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.studies.identification import identify
from twinsync.sysid.armax import IdentificationError, check_model, identify_model

progress = progress_for("sysid_seeds")


def seed_range(text: str) -> list[int]:
    """``"0-29"`` or ``"3,7,26"``."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def one_seed(seed: int) -> dict:
    cfg = RunConfig(seed=seed)
    true = cfg.plant.acceleration_gain
    row: dict = {"seed": seed, "true_gain": true, "refused": None, "fit_s": None, "deterministic": None}
    try:
        model, trace = identify(cfg)
    except IdentificationError as exc:
        model, check = exc.model, exc.check
        row["refused"] = str(exc).removeprefix("identification refused: ")
    else:
        check = check_model(model, trace.u, trace.y)
        t = time.perf_counter()
        again, _ = identify_model(trace.u, trace.y, cfg.plant.Ts)
        row["fit_s"] = time.perf_counter() - t
        row["deterministic"] = again == model
    nan = float("nan")
    row["gain"] = model.acceleration_gain if model is not None else nan
    row["gain_error"] = row["gain"] / true - 1.0
    row.update({k: getattr(check, k) if check is not None else nan
                for k in ("gain_se", "data_gain", "val_fit_pct", "val_var_ratio", "off_beam")})
    return row


def fmt(x: float, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=seed_range, default=seed_range("0-29"), help="e.g. 0-29 or 3,26,29")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = p.parse_args()
    rows = []
    for seed in args.seeds:
        progress(f"seed {seed}")
        rows.append(one_seed(seed))
    ok = [r for r in rows if r["refused"] is None]
    errs = [r["gain_error"] for r in ok]
    summary = {
        "seeds": len(rows),
        "refused": len(rows) - len(ok),
        "rms_gain_error": math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else None,
        "worst_gain_error": max(errs, key=abs) if errs else None,
        "worst_seed": ok[max(range(len(ok)), key=lambda i: abs(errs[i]))]["seed"] if ok else None,
        "median_fit_s": sorted(r["fit_s"] for r in ok)[len(ok) // 2] if ok else None,
        "deterministic": all(r["deterministic"] for r in ok),
    }
    if args.json:
        print(json.dumps({"host": host(), "rows": rows, "summary": summary}, indent=2))
        return 0
    head = ("seed", "gain", "error", "se", "DI fit", "val fit %", "val ratio", "off beam", "fit s", "refused (reason)")
    body = [(str(r["seed"]), fmt(r["gain"], "+.4f"), fmt(r["gain_error"], "+.1%"),
             fmt(r["gain_se"] / abs(r["gain"]) if r["gain"] == r["gain"] else None, ".1%"),
             fmt(r["data_gain"], "+.4f"), fmt(r["val_fit_pct"], ".1f"), fmt(r["val_var_ratio"], ".3f"),
             fmt(r["off_beam"], ".1%"), fmt(r["fit_s"], ".2f"), r["refused"] or "")
            for r in rows]
    print(table([head, *body]))
    s = summary
    worst = "-" if s["worst_gain_error"] is None else f"{s['worst_gain_error']:+.1%} (seed {s['worst_seed']})"
    rms = "-" if s["rms_gain_error"] is None else f"{s['rms_gain_error']:.1%}"
    print(f"\n{s['seeds']} seeds vs true gain {rows[0]['true_gain']:+.4f}: RMS gain error {rms} over the "
          f"{s['seeds'] - s['refused']} accepted, worst {worst}; refused {s['refused']}; median fit "
          f"{fmt(s['median_fit_s'], '.2f')} s; deterministic (re-fit equal): {'yes' if s['deterministic'] else 'NO'}")
    h = host()
    print(f"host: python {h['python']}, {h['cpus']} cpus, load {h['loadavg_1m']:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
