"""Score run logs (MCAP): the same table and JSON as `twinsync experiment`, from one or several logs.

One log: the paper-style table (or, with --json, exactly the result object of `twinsync experiment --json`).
Several logs: one table with a row per run (file stem + architecture); --json gives {"runs": [{"path", ...}]}.
--plot DIR writes Fig. 5-style outputs (y and y') and Fig. 6-style errors (with the 2 % band) overlaid across
the runs, named after the logs (a rerun replaces its own figures). A log cut short (crash) is refused: run
`twinsync recover` on it first. A log with segments (a restarted evaluator wrote ``x.seg1.mcap``...) is read
with them, stitched (twinsync.logs.segments). A fleet's log
(``twinsync up --fleet``) is reported on its own: the fleet-wide metrics and a row per plant (--json: the fleet
result object, as ``up --fleet --json``), streamed from the log (twinsync.fleet.report).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from twinsync.logs.mcap_log import LogError
from twinsync.logs.run_log import RunData
from twinsync.logs.segments import load_stitched
from twinsync.nodes.rejections import refused_phrase
from twinsync.report.table import format_table, network_phrase
from twinsync.services.cli import args as ca


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap", help="run log(s) written by the evaluator")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="write fig5_outputs_<log>-<hash>.png and fig6_errors_<log>-<hash>.png (all runs overlaid; "
                        "named after the logs: a rerun replaces its own) into DIR")
    p.add_argument("--force", action="store_true", help="(accepted; figures are named after their logs)")


def plot_files(folder: Path, logs: list[Path], *identity) -> list[Path]:
    """The files ``--plot`` writes into ``folder`` (made) for ``logs``: Fig. 5-style outputs and Fig. 6-style
    errors, named after the first log's stem (and how many more) and a hash of ``identity`` (default the logs'
    resolved paths), so the same figures always are the same files (a rerun replaces its own) and other files are
    never touched; each
    checked as a command's output (:func:`~twinsync.services.cli.run_args.output_file`); ValueError (one line)
    otherwise."""
    from twinsync.report.plots import figure_paths, figure_stem
    from twinsync.services.cli.run_args import output_file, writable_dir

    d = writable_dir(folder, "plot folder")
    name = Path(logs[0]).stem + (f"-and-{len(logs) - 1}" if len(logs) > 1 else "")
    paths = list(figure_paths(d, figure_stem(name, *(identity or [os.path.realpath(p) for p in logs]))))
    return [output_file(p, "plot", force=True, inputs=tuple(logs)) for p in paths]


def _load(path: Path) -> tuple[RunData, dict]:
    try:
        run, segments = load_stitched(path)
        res = run.result()
        if segments is not None:
            res["segments"] = segments
        return run, res
    except LogError as exc:
        raise ca.UsageError(str(exc)) from None
    except (KeyError, TypeError, ValueError) as exc:  # a message without the fields of our layout
        raise ca.UsageError(f"{path} is not a valid twinsync run log (bad message: {type(exc).__name__}: {exc})") \
            from None


def _labels(runs: list[RunData]) -> list[str]:
    """``stem arch`` per run; the full path instead of the stem where two runs would share a label."""
    labels = [f"{Path(r.path).stem} {r.arch}" for r in runs]
    dup = {lb for lb in labels if labels.count(lb) > 1}
    return [f"{r.path} {r.arch}" if lb in dup else lb for r, lb in zip(runs, labels, strict=True)]


def _title(run: RunData, res: dict) -> str:
    m = run.meta
    return (f"{run.path} ({run.arch}, clock {m.clock}): seed {res['seed']}, scenario {res['scenario']}, "
            f"{network_phrase(res)}, {res['packets_lost']} packets lost")


def _stitched(path: str, seg: dict) -> str:
    gaps = ", ".join(f"k {g['first_k']}..{g['last_k']} ({g['seconds']:.2f} s)" for g in seg["gaps"]) or "none"
    return f"note: {path}: stitched from {seg['count']} segments; gaps no segment holds: {gaps}"


def _notes(runs: list[RunData], results: list[dict] | None = None) -> list[str]:
    out = [_stitched(r.path, res["segments"]) for r, res in zip(runs, results or [], strict=False)
           if "segments" in res]
    out += [f"note: {r.path}: {r.missing} samples have a plant truth or a twin output but not both (not scored)"
           for r in runs if r.missing]
    for r in runs:
        rej = r.rejected
        if rej["total"]:
            out.append(f"note: {r.path}: {refused_phrase(rej)}; /rejected in the log, by reason in --json)")
        if r.partial:
            of = f" of {r.expected}" if r.expected is not None else ""
            end = "" if r.ended else "; the plant's end is missing"
            out.append(f"warning: {r.path} is a partial run: {len(r.k)}{of} samples scored (stopped early, a "
                       f"service died, or cut short){end}")
    return out


def _plots(paths: list[Path], runs: list[RunData], labels: list[str], results: list[dict]) -> list[str]:
    """Both figures of the runs, titled by what they share: the label of a single run, else the runs' seed,
    scenario and link where they agree."""
    from twinsync.report.plots import RunSeries, plot_runs_errors, plot_runs_outputs

    series = [RunSeries(lb, r.t, r.r, r.y_twin, beam_length=r.meta.config.plant.L)
              for r, lb in zip(runs, labels, strict=True)]
    same = [v for v in ({f"seed {res['seed']}" for res in results}, {f"scenario {res['scenario']}" for res in results},
                        {network_phrase(res) for res in results}) if len(v) == 1]
    sub = labels[0] if len(runs) == 1 else " · ".join(v.pop() for v in same)
    f5 = plot_runs_outputs(paths[0], series, title=f"Plant and twin outputs\n{sub}".strip())
    f6 = plot_runs_errors(paths[1], series, title=f"Synchronization error y - y' (vs true position)\n{sub}".strip())
    return [str(f5), str(f6)]


def fleet_log(path: Path) -> bool:
    from twinsync.fleet.report import is_fleet_log
    from twinsync.logs.mcap_log import LogScan

    try:
        return is_fleet_log(LogScan(path))
    except LogError:  # not readable as it is: the single-plant path says why (or stitches its segments)
        return False


def _fleet_report(args: argparse.Namespace) -> int:
    from twinsync.fleet.report import fleet_log_result, format_fleet

    if len(args.logs) > 1 or args.plot is not None:
        raise ca.UsageError("a fleet log is reported on its own (one log, without --plot)")
    try:
        result = fleet_log_result(str(args.logs[0]))
    except LogError as exc:
        raise ca.UsageError(str(exc)) from None
    if args.json:
        ca.print_json(result)
    else:
        print(format_fleet(result, per_plant=True))
    return 0


def run(args: argparse.Namespace) -> int:
    """Exit 0: every log scored (a partial run among them too: said in one warning, ``complete: false`` in
    --json); 2: a log it cannot score (one line)."""
    if any(fleet_log(p) for p in args.logs if p.suffix == ".mcap" and p.is_file()):
        return _fleet_report(args)
    try:
        plot_paths = plot_files(args.plot, args.logs) if args.plot is not None else None
    except ValueError as exc:
        raise ca.UsageError(str(exc)) from None
    return show(args.logs, args.json, plot_paths)


def show(paths: list[Path], as_json: bool = False, plot_paths: list[Path] | None = None,
         names: list[str] | None = None, title: str | None = None, json_from: int = 0) -> int:
    """Score the logs at ``paths`` and print their table (one run: the paper-style table; several: a row each,
    labelled by ``names`` (default the file stem) and architecture, under ``title``) or, ``as_json``, the results
    of ``paths[json_from:]``; with ``plot_paths``, the figures of every run."""
    loaded = [_load(p) for p in paths]
    runs = [r for r, _ in loaded]
    results = [res for _, res in loaded]
    labels = [f"{n} {r.arch}" for n, r in zip(names, runs, strict=True)] if names else _labels(runs)
    plots = _plots(plot_paths, runs, labels, results) if plot_paths is not None else None
    if as_json:
        runs, results = runs[json_from:], results[json_from:]
        out: dict = dict(results[0]) if len(runs) == 1 else {
            "runs": [{"path": r.path, **res} for r, res in zip(runs, results, strict=True)]}
        if plots is not None:
            out["plots"] = plots
        for note in _notes(runs, results):
            ca.progress(note)
        ca.print_json(out)
        return 0
    if len(runs) == 1:
        print(format_table(results[0], title=_title(runs[0], results[0])))
    else:
        combined = {"architectures": {lb: res["architectures"][r.arch]
                                      for r, res, lb in zip(runs, results, labels, strict=True)}}
        bounds = [res["bound"] for res in results]
        if all(b == bounds[0] for b in bounds):
            combined["bound"] = bounds[0]  # one model and delay: one bound line
        measured = [lb for res, lb in zip(results, labels, strict=True) if res.get("reference") == "measured"]
        if measured and len(measured) == len(results):
            combined["reference"] = "measured"  # every run a PLC's: every figure against its measured y
        print(format_table(combined, title=title or f"{len(runs)} runs"))
        if measured and len(measured) < len(results):
            print(f"note: {', '.join(measured)}: scored against the measured y (no truth), not comparable with the "
                  "other runs' true figures")
        for r, res, lb in zip(runs, results, labels, strict=True):
            print(f"  {lb}: seed {res['seed']}, scenario {res['scenario']}, clock {r.meta.clock}, "
                  f"{network_phrase(res)}, {res['packets_lost']} packets lost, "
                  f"{res['samples']} samples, identified gain {res['acceleration_gain']:.4f}")
    for note in _notes(runs, results):
        print(note)
    if plots:
        print("plots: " + ", ".join(plots))
    return 0
