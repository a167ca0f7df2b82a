"""The paper-style results table (architecture x metric) as text, shared by every command that scores runs."""

from __future__ import annotations

import math


def _f(v: float | None, unit: str = "", digits: int = 4) -> str:
    if v is None:
        return "never"
    if abs(v) >= 100:
        return f"{v:.3g}{unit}"
    return f"{v:.{digits}f}{unit}"


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} ms"


def _settle(m: dict, key: str, seeds: int | None) -> str:
    """A settling time; over seeds, the mean of those that settled and how many did ("16.0 s (9/10)")."""
    text = _f(m[key], " s", 2)
    count = m.get(key.replace("settling_time", "settled_runs").removesuffix("_s"))
    return text if seeds is None or count is None else f"{text} ({count}/{seeds})"


def _runs(m: dict, key: str, seeds: int | None) -> str:
    """ " (k/n)": over seeds, how many runs had the figure before it."""
    return f" ({m[key]}/{seeds})" if seeds and key in m else ""


def network_phrase(result: dict) -> str:
    """The run's link for a title: its label (``delay 40 ms · loss 2.5%``, or the netem profile's), or, for a
    result from before the label, its delay and loss."""
    return result.get("network") or f"delay {result['delay_s'] * 1000:g} ms, loss {result['loss']:.1%}"


def _event_lines(archs: dict[str, dict], has: str, title: str, after: str, latency: str, row) -> list[str]:
    """A block of per-architecture lines, if the runs had ``has``: the title (and ``after`` if a run had a fault,
    its ``latency``), then ``row(m)`` of each architecture's metrics."""
    rows = {a: m for a, m in archs.items() if has in m}
    if not rows:
        return []
    width = max(len(a) for a in rows)
    return [title + (after if any(latency in m for m in rows.values()) else "")] + [
        f"  {a.ljust(width)}  {row(m)}" for a, m in rows.items()]


def _false(count: float, hours: float, rate: float | None, seeds: int | None) -> str:
    return f"{_count(count, seeds)} false in {hours:.3g} h ({'-' if rate is None else f'{rate:.3g}'}/h)"


def _alarm_lines(archs: dict[str, dict], seeds: int | None) -> list[str]:
    """The sync alarms of each architecture (twinsync.monitor.health), if the runs had them; over seeds, means."""
    def row(m: dict) -> str:
        text = (f"{_count(m['alarms_raised'], seeds)} raised; "
                + _false(m["false_alarms"], m["in_sync_hours"], m["false_alarms_per_hour"], seeds))
        if "alarm_latency_s" in m:
            lost, late = m["lost_sync_s"], m["alarm_latency_s"]
            text += ("; lost sync " + ("never" if lost is None else f"+{lost:.2f} s")
                     + _runs(m, "lost_sync_runs", seeds) + ", alarm " + ("none" if late is None else f"+{late:.2f} s")
                     + _runs(m, "alarmed_runs", seeds))
        return text

    return _event_lines(archs, "alarms_raised", f"sync alarms{' per run' if seeds else ''}: raised; false (raised "
                        "after a whole second in sync, by the truth) per hour in sync",
                        "; after the fault: lost sync (truth) and the alarm", "alarm_latency_s", row)


def _fault_lines(archs: dict[str, dict], seeds: int | None) -> list[str]:
    """The fault detectors of each architecture (twinsync.monitor.fault), if the runs had them; over seeds, means."""
    def row(m: dict) -> str:
        text = _false(m["false_detections"], m["fault_free_hours"], m["false_detections_per_hour"], seeds)
        if "detection_latency_s" in m:
            late = m["detection_latency_s"]
            text += "; detected " + ("never" if late is None else f"+{late:.2f} s") + _runs(m, "detected_runs", seeds)
        return text

    return _event_lines(archs, "detections", f"fault detections{' per run' if seeds else ''}: false (before the "
                        "fault) per hour", "; after the fault: the first detection", "detection_latency_s", row)


def _count(n: float, seeds: int | None) -> str:
    """A count for people: a single run's as an integer, a mean over seeds with 3 significant figures at most
    (``1.33``; whole from 1000 on)."""
    if not seeds or abs(n) >= 1000:
        return f"{n:.0f}"
    return f"{n:.3g}"


def _headline_lines(h: dict, archs: dict[str, dict], bound: dict | None) -> list[str]:
    """The headline (:class:`twinsync.scoring.result.Headline`): the best fixed architecture's steady ratio with
    its interval, its whole-run ratio, every architecture's steady ratio, and what the window leaves in."""
    ci, n, window = h["ratio_steady_ci95"], h["seeds"], h["settle_window_s"]
    spread = (f", 95 % t-interval [{ci[0]:.3f}, {ci[1]:.3f}] over n = {n} seeds" if ci is not None
              else " (one run: no interval)")
    lines = [f"headline: best fixed architecture {h['best_fixed_arch']}, steady (t >= {window:g} s) "
             f"{h['mean_abs_steady']:.4f} m against the steady bound (c) {h['bound_steady']:.4f} m: "
             f"{h['ratio_steady']:.3f} x{spread}; whole run {h['ratio_run']:.3f} x (c) over the run",
             "  steady ratio per architecture: "
             + ", ".join(f"{a} {r:.3g}" for a, r in h["ratio_steady_by_arch"].items())]
    late = [f"{a} {m['settling_time_robust_s']:.2f} s" for a, m in archs.items()
            if (m.get("settling_time_robust_s") or 0.0) > window]
    settle = (bound or {}).get("run_settle_s")
    if settle is not None and settle > window:
        late.insert(0, f"bound (c) {settle:.2f} s")
    if late:
        lines.append(f"  settled (robust rule) after the {window:g} s window, so their steady figures hold some "
                     "transient: " + ", ".join(late))
    return lines


def _paper_lines(archs: dict[str, dict], bound: dict | None) -> list[str]:
    """How the figures at hand compare with the paper's: which settling rule gives the paper's times, and where
    and why the ranking differs (nothing without the paper's II and III)."""
    from twinsync.config import NetworkConfig
    from twinsync.scoring.headline import run_bound, steady_bound
    from twinsync.twins.names import ARCHITECTURES

    name = {a: f"{ARCHITECTURES[a].numeral} {a}".strip() for a in archs if a in ARCHITECTURES}
    paper = {ARCHITECTURES[a].numeral: (a, ARCHITECTURES[a].paper) for a in name
             if ARCHITECTURES[a].paper is not None and ARCHITECTURES[a].paper.mean_abs_error is not None}
    if not {"II", "III"} <= paper.keys() or not bound:
        return []
    (ii, p_ii), (iii, p_iii) = paper["II"], paper["III"]
    net = NetworkConfig()
    paper_link = math.isclose(bound["delay_s"], net.delay_s) and math.isclose(bound["loss"], net.loss)
    link = ("the paper's link" if paper_link else
            f"NOT the paper's link, {net.delay_s * 1e3:g} ms, {net.loss:.1%}")
    # settling: the rule whose times lie nearest the paper's (log distance over II and III)
    rules = {"settle": "settling_time_s", "settle robust": "settling_time_robust_s"}
    dist = {r: sum(abs(math.log(archs[a][k] / p.settling_time_s)) for a, p in paper.values())
            for r, k in rules.items() if all(archs[a][k] is not None for a, _ in paper.values())}
    times = "; ".join(f"{r} II {_f(archs[ii][k], ' s', 2)}, III {_f(archs[iii][k], ' s', 2)}"
                      for r, k in rules.items())
    near = f"nearest our {min(dist, key=dist.__getitem__)}" if dist else "not matched: no rule of ours settled both"
    lines = [f"compared with the paper ({link}):",
             f"  settling: the paper's rule (|y - y'| within 2 % of y) is our settle on raw |e| against the truth "
             f"(against the measured y the noise alone leaves the band); its times (II {p_ii.settling_time_s:g} s, "
             f"III {p_iii.settling_time_s:g} s) are {near} ({times}): raw |e|'s is set by the last noise spike"]
    ours = sorted(name, key=lambda a: archs[a]["mean_abs_error_true"])
    lines.append("  ranking by mean|e|: here " + " < ".join(f"{name[a]} {archs[a]['mean_abs_error_true']:.4f}"
                                                          for a in ours)
                 + f" m; the paper III {p_iii.mean_abs_error:g} < II {p_ii.mean_abs_error:g} m")
    m_ii, m_iii = archs[ii]["mean_abs_error_true"], archs[iii]["mean_abs_error_true"]
    s_ii, s_iii = archs[ii].get("mean_abs_error_true_steady"), archs[iii].get("mean_abs_error_true_steady")
    lines.append(f"  {'II below III: the ranking differs' if m_ii < m_iii else 'III below II, as in the paper'}; "
                 f"II/III = {m_ii / m_iii:.2f} here, {p_ii.mean_abs_error / p_iii.mean_abs_error:.2f} in the paper. "
                 f"Its II is {p_ii.mean_abs_error / m_ii:.1f} x ours"
                 + (f", whose whole run is {m_ii / s_ii - 1:+.0%} on its steady mean|e| (it starts from the first "
                    f"measurement): the paper's II mean carries a long transient ({p_ii.settling_time_s:g} s)"
                    if s_ii else ""))
    if s_ii and s_iii:
        steady, over_run = steady_bound(bound), run_bound(bound)
        lines.append(f"  steady, III is {s_iii / steady:.2f} x (c), II {s_ii / steady:.2f} x: III's PID tracks the "
                     f"delayed raw measurement (noise and the {bound['delay_s'] * 1e3:g} ms delay pass through), II "
                     f"filters and predicts across the delay. The paper's III is {p_iii.mean_abs_error / over_run:.2f} "
                     "x our (c) over the run, which no twin beats in expectation with what reaches the cloud")
    return lines


def format_table(result: dict, title: str = "", seeds: int | None = None, headline: dict | None = None,
                 compare: bool = True) -> str:
    """Text table of a result dict as printed by ``twinsync experiment --json`` (one run, or with ``seeds`` the
    mean over that many seeds); under it the headline (``headline``, default the result's own) and, with
    ``compare``, how the figures compare with the paper's."""
    measured = result.get("reference") == "measured"  # no truth: the "true" figures are against the measured y
    vs = "vs y" if measured else "true"
    head = ("architecture", f"mean|e| {vs}", "mean|e| meas", f"RMS {vs}", "max|e|>25s", "settle", "settle robust",
            "paper mean|e|", "paper settle")
    from twinsync.twins.names import ARCHITECTURES  # here: the evaluator imports this module, not the twins

    rows = [head]
    for arch, m in result["architectures"].items():
        late_max = m["max_abs_error_after_25s_true"]
        registered = ARCHITECTURES.get(arch.split()[-1])  # a row may be labelled "<run> <architecture>"
        paper = registered.paper if registered is not None else None  # the paper's published figures
        if paper is None:
            pm, ps = "-", "-"
        elif paper.note:
            pm, ps = paper.note, paper.note
        else:
            pm, ps = _f(paper.mean_abs_error, " m"), _f(paper.settling_time_s, " s", 2)
        rows.append((
            arch, _f(m["mean_abs_error_true"], " m"), _f(m["mean_abs_error_measured"], " m"),
            _f(m["rms_error_true"], " m"), "-" if late_max is None else _f(late_max, " m"),
            _settle(m, "settling_time_s", seeds), _settle(m, "settling_time_robust_s", seeds), pm, ps,
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = [title] if title else []
    for i, r in enumerate(rows):
        cells = (c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in enumerate(zip(r, widths, strict=True)))
        lines.append("  ".join(cells))
        if i == 0:
            lines.append("  ".join("-" * w for w in widths))
    if measured:
        lines.append("scored against the measured y: the plant has no truth (a PLC's u and y alone), so every error "
                     "includes the measurement noise, and no bound applies")
    lines += _alarm_lines(result["architectures"], seeds)
    lines += _fault_lines(result["architectures"], seeds)
    for p in result.get("link_periods", []):
        err = "-" if p["mean_abs_error_true"] is None else f"{p['mean_abs_error_true']:.4f} m"
        lines.append(f"link from sample {p['from_k']} ({p['from_s']:.2f} s, {p['samples']} samples): mean|e| true "
                     f"{err} -- {p['network']}")
    b = result.get("bound")
    if b:
        lines.append(
            f"bound (c) (true model, {b['delay_s'] * 1e3:g} ms, {b['loss']:.1%} loss, from the twin's prior): mean|e| "
            f"{b['run_mean_abs']:.4f} m over the run (steady {b['with_loss_mean_abs']:.4f} m; (a) no loss "
            f"{b['true_mean_abs_predicted']:.4f} m; vs measured {b['run_mean_abs_measured']:.4f} m)")
        if b.get("link_approximation"):
            lines.append(f"  (approximate for this link: {b['link_approximation']})")
        if "link_mc_run_mean_abs" in b:
            lines.append(f"  (c) over the link's own loss process ({b['link_mc_patterns']:.0f} patterns, loss "
                         f"{b['link_mc_loss']:.1%}): {b['link_mc_run_mean_abs']:.4f} m over the run, steady "
                         f"{_f(b.get('link_mc_steady_mean_abs'), ' m')} (+-{b['link_mc_run_mean_abs_se']:.1e}): the "
                         "headline's bound, as this loss is not independent")
        if "pattern_run_mean_abs" in b:
            lines.append(f"  (c) on this run's arrival pattern (loss {b['pattern_loss']:.1%}): "
                         f"{b['pattern_run_mean_abs']:.4f} m over the run, steady "
                         f"{_f(b.get('pattern_steady_mean_abs'), ' m')}")
        lines.append(
            f"bound (b) (identified model): it claims {b['mean_abs_predicted']:.4f} m, a filter on it achieves "
            f"{b['identified_actual_mean_abs']:.4f} m on the true plant")
    r = result.get("bound_ratio")
    head = headline if headline is not None else result.get("headline")
    if r:
        who = (f"each seed's best twin, picked by the truth (most often {r['best']})"
               if head and head.get("seeds", 1) > 1 else f"best twin {r['best']}")
        lines.append(f"{who}: {r['mean_abs']:.4f} m = {r['ratio']:.2f} x bound (c)"
                     + (f" (one run scatters +-{r['ratio_sd']:.2f})" if "ratio_sd" in r else ""))
    if head:
        lines += _headline_lines(head, result["architectures"], b)
    if compare:
        lines += _paper_lines(result["architectures"], b)
    if "acceleration_gain" in result:
        lines.append(f"identified acceleration gain {result['acceleration_gain']:.4f} m/s^2/rad "
                     f"(true linearisation {result.get('true_acceleration_gain', float('nan')):.4f})")
    lateness = result.get("lateness")
    if lateness:
        from twinsync.nodes.clock import fell_behind

        parts = [f"{name} {s['late_ticks']}/{s['ticks']} (p99 {_ms(s['p99_ms'])}, max {_ms(s['max_ms'])})"
                 for name, s in lateness.items()]
        lines.append("real time, late ticks (> half a period): " + ", ".join(parts))
        for name, s in lateness.items():
            if (why := fell_behind(s)) is not None:
                lines.append(f"warning: the {name} {why}")
    plant = result.get("plant") or {}
    if plant.get("samples_off_beam"):
        lines.append(f"note: the ball passed the beam's end in {plant['samples_off_beam']} samples from t = "
                     f"{plant['first_off_beam_s']:.2f} s; configs/beam-2m.toml keeps it on a 2 m beam")
    return "\n".join(lines)


__all__ = ["format_table", "network_phrase"]
