"""Identification over seeds and experiment lengths: ``twinsync.studies.identification.identification`` (the closed-loop
experiment + checked ARMAX PEM fit + the cost of its uncertainty to the twin) for each seed and duration, one row each.

Columns: the identified acceleration gain (m/s^2/rad) and its error against the true linearisation (-0.2100),
the gain's stated standard error (PEM information matrix at the least-informative noise model the data allow)
relative to the gain, the data's own double-integrator fit,
the validation fit (one-step NRMSE on the last 30 % of a model fitted on the first 70 %) and variance ratio,
the share of samples with the ball off the beam, the fit's time (s; the fit alone, re-run on the recorded
u and y, which also checks it is deterministic; --no-refit skips it), the expected cost of the fit's uncertainty
to the twin (``twinsync.scoring.model_cost``: a fraction of its sync error, refused beyond ``identify.max_cost``)
and the experiment length that would do, whether the gain error lies within 3 of the fit's stated standard errors
and, if refused, the reason. A refused fit's figures are those of the model that was refused (if it got as far as
fitting). Summary per duration: accepted, refused (by a check, by its cost), RMS and worst gain error of the
accepted fits, and the accepted fits whose gain error exceeds 3 standard errors. A script, not a test: no
assertions.

    .venv/bin/python bench/sysid_seeds.py [--seeds 0-29] [--durations 300] [--no-refit] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from benchlib import host, progress_for, table

from twinsync.config import RunConfig
from twinsync.studies.identification import identification
from twinsync.sysid.armax import IdentificationError, identify_model

progress = progress_for("sysid_seeds")


def seed_range(text: str) -> list[int]:
    """``"0-29"`` or ``"3,7,26"``."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def one_seed(seed: int, duration_s: float = 300.0, refit: bool = True) -> dict:
    cfg = RunConfig(seed=seed).with_overrides({"identify.duration_s": duration_s})
    true = cfg.plant.acceleration_gain
    row: dict = {"seed": seed, "duration_s": duration_s, "true_gain": true, "refused": None, "fit_s": None,
                 "deterministic": None, "cost": None, "cost_se": None, "needed_s": None}
    try:
        model, trace, check, cost = identification(cfg, accept_uncertain=True)  # a costly fit: refused below
    except IdentificationError as exc:
        model, check = exc.model, exc.check
        row["refused"] = str(exc).removeprefix("identification refused: ")
    else:
        row.update(cost=cost.fraction, cost_se=cost.fraction_se, needed_s=cost.duration_needed_s)
        if check.failed or not cost.ok:
            row["refused"] = check.failed[0] if check.failed else f"cost {cost.fraction:.0%} > {cost.limit:.0%}"
        if refit and not check.failed:
            t = time.perf_counter()
            again, _ = identify_model(trace.u, trace.y, cfg.plant.Ts)
            row["fit_s"] = time.perf_counter() - t
            row["deterministic"] = again == model
    nan = float("nan")
    row["gain"] = model.acceleration_gain if model is not None else nan
    row["gain_error"] = row["gain"] / true - 1.0
    row.update({k: getattr(check, k) if check is not None else nan
                for k in ("gain_se", "data_gain", "val_fit_pct", "val_var_ratio", "off_beam")})
    # the error in units of the fit's own standard error (the fit's claim, judged against the truth)
    row["error_in_se"] = abs(row["gain"] - true) / row["gain_se"] if row["gain_se"] > 0 else nan
    return row


def summarise(rows: list[dict]) -> dict:
    """Accepted / refused (by a check, by the cost), gain errors of the accepted, fits beyond 3 standard errors."""
    ok = [r for r in rows if r["refused"] is None]
    errs = [r["gain_error"] for r in ok]
    fitted = [r for r in rows if r["cost"] is not None]
    return {
        "seeds": len(rows),
        "accepted": len(ok),
        "refused": len(rows) - len(ok),
        "refused_by_cost": sum(1 for r in fitted if r["refused"] is not None),
        "rms_gain_error": math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else None,
        "worst_gain_error": max(errs, key=abs) if errs else None,
        "worst_seed": ok[max(range(len(ok)), key=lambda i: abs(errs[i]))]["seed"] if ok else None,
        "beyond_3se": [r["seed"] for r in ok if not r["error_in_se"] <= 3.0],
        "worst_error_in_se": max((r["error_in_se"] for r in ok), default=None),
        "worst_cost_accepted": max((r["cost"] for r in ok), default=None),
        "median_needed_s": (sorted(r["needed_s"] for r in fitted if r["needed_s"] is not None) or [None])[
            len([r for r in fitted if r["needed_s"] is not None]) // 2],
        "median_fit_s": sorted(r["fit_s"] for r in ok)[len(ok) // 2] if ok and ok[0]["fit_s"] is not None else None,
        "deterministic": all(r["deterministic"] for r in ok if r["deterministic"] is not None),
    }


def fmt(x: float, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=seed_range, default=seed_range("0-29"), help="e.g. 0-29 or 3,26,29")
    p.add_argument("--durations", type=lambda t: [float(x) for x in t.split(",")], default=[300.0],
                   help="experiment lengths, s, e.g. 30,60,300 (default 300)")
    p.add_argument("--no-refit", dest="refit", action="store_false", help="skip the timed, deterministic re-fit")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = p.parse_args()
    rows = []
    for duration in args.durations:
        for seed in args.seeds:
            progress(f"{duration:g} s, seed {seed}")
            rows.append(one_seed(seed, duration, args.refit))
    summaries = {f"{d:g}": summarise([r for r in rows if r["duration_s"] == d]) for d in args.durations}
    if args.json:
        print(json.dumps({"host": host(), "rows": rows, "summary": summaries}, indent=2))
        return 0
    head = ("T s", "seed", "gain", "error", "se", "|err|/se", "cost", "needs s", "DI fit", "val fit %", "val ratio",
            "off beam", "fit s", "refused (reason)")
    body = [(f"{r['duration_s']:g}", str(r["seed"]), fmt(r["gain"], "+.4f"), fmt(r["gain_error"], "+.1%"),
             fmt(r["gain_se"] / abs(r["gain"]) if r["gain"] == r["gain"] else None, ".1%"),
             fmt(r["error_in_se"], ".2f"), fmt(r["cost"], ".1%"), fmt(r["needed_s"], ".0f"),
             fmt(r["data_gain"], "+.4f"), fmt(r["val_fit_pct"], ".1f"), fmt(r["val_var_ratio"], ".3f"),
             fmt(r["off_beam"], ".1%"), fmt(r["fit_s"], ".2f"), (r["refused"] or "")[:60])
            for r in rows]
    print(table([head, *body]))
    head = ("T s", "seeds", "accepted", "refused (cost)", "RMS err", "worst err (seed)", "worst |err|/se",
            "beyond 3 se", "worst cost acc.", "median needs s")
    body = []
    for d, s in summaries.items():
        worst = "-" if s["worst_gain_error"] is None else f"{s['worst_gain_error']:+.1%} ({s['worst_seed']})"
        body.append((d, str(s["seeds"]), str(s["accepted"]), f"{s['refused']} ({s['refused_by_cost']})",
                     fmt(s["rms_gain_error"], ".1%"), worst, fmt(s["worst_error_in_se"], ".2f"),
                     ",".join(map(str, s["beyond_3se"])) or "none", fmt(s["worst_cost_accepted"], ".1%"),
                     fmt(s["median_needed_s"], ".0f")))
    print()
    print(table([head, *body]))
    if args.refit:
        print(f"deterministic (re-fit equal): {'yes' if all(s['deterministic'] for s in summaries.values()) else 'NO'}")
    h = host()
    print(f"host: python {h['python']}, {h['cpus']} cpus, load {h['loadavg_1m']:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
