"""The plant's CPU per sample, before and after its optimisation, side by side in one run.

"before" is the plant, controller and local loop as they were, frozen in ``tests/test_plant_pinned.py`` (which
checks that "after" gives the same numbers to the bit); "after" is ``simulate(LocalLoop.of_run(cfg), n)``. The
frozen loop builds plain tuples (not the old frozen-dataclass samples, nor a trace), so "before" is, if anything,
too fast. Rows: the paper scenario (ideal servo, noise), a servo lag, a run with faults, and the lockstep plant's
work per sample without Zenoh (a step, its uplink and truth messages, their batches: before with encode() per
message and the frozen loop, after with wire.encode_messages_batch). CPU seconds (process_time), best of
``--repeat``, before and after interleaved. The load average is printed: compare figures of the same run only.

    .venv/bin/python bench/bench_plant.py [--repeat 5] [--samples 5000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from benchlib import host, progress_for, table

from twinsync.config import FaultConfig, RunConfig
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.wire.messages import TruthSample, UplinkSample, encode, encode_batch, encode_messages_batch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import test_plant_pinned as frozen  # noqa: E402  (the code before, kept verbatim by the pinning test)

progress = progress_for("bench_plant")
BATCH = 256  # lockstep.batch's default: samples per batch message


def cases(n: int) -> dict[str, RunConfig]:
    base = RunConfig().with_overrides({"scenario.duration_s": n * RunConfig().plant.Ts})
    return {"paper (ideal servo, noise)": base,
            "servo lag 0.05 s": base.with_overrides({"plant.servo_tau": 0.05}),
            "faults (mass, sensor bias)": replace(base, faults=(FaultConfig("mass", 1.0, 1.5),
                                                                FaultConfig("sensor-bias", 2.0, 0.01)))}


def lockstep_work(cfg: RunConfig, n: int, old: bool) -> None:
    """The lockstep plant's loop body (services/single/plant.py _lockstep) without the publishers."""
    plant = "plant"
    if old:
        rows = iter(frozen._reference(cfg, n)[0])  # the frozen loop first, then the old per-message encoding
        step = lambda: next(rows)  # noqa: E731
    else:
        loop = LocalLoop.of_run(cfg)
        step = loop.step
    for k0 in range(0, n, BATCH):
        ups, truths = [], []
        for _ in range(min(BATCH, n - k0)):
            s = step()
            k, t, u, y, r, rdot, sp, off = s[:8]
            ups.append(UplinkSample(plant, k, t, u, y, time.time_ns()))
            truths.append(TruthSample(plant, k, t, r, rdot, u, y, sp, off))
        if old:
            encode_batch(plant, "uplink", [encode(m) for m in ups])
            encode_batch(plant, "truth", [encode(m) for m in truths])
        else:
            encode_messages_batch(plant, "uplink", ups)
            encode_messages_batch(plant, "truth", truths)


def cpu_us(f, n: int) -> float:
    t = time.process_time()
    f()
    return (time.process_time() - t) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--samples", type=int, default=5000, help="samples per run (default 5000: the 50 s scenario)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    n = args.samples
    load_before = os.getloadavg()
    rows = []
    for name, cfg in cases(n).items():
        progress(name)
        loop = LocalLoop.of_run(cfg)
        same = frozen._bits([frozen._fields(loop.step()) for _ in range(500)]) == frozen._bits(
            frozen._reference(cfg, 500)[0])
        before = min(cpu_us(lambda cfg=cfg: frozen._reference(cfg, n), n) for _ in range(args.repeat))
        after = min(cpu_us(lambda cfg=cfg: simulate(LocalLoop.of_run(cfg), n), n) for _ in range(args.repeat))
        rows.append({"case": f"simulate: {name}", "before_us": before, "after_us": after, "same_numbers": same})
    progress("lockstep plant work")
    cfg = cases(n)["paper (ideal servo, noise)"]
    before = after = float("inf")
    for _ in range(args.repeat):  # interleaved
        before = min(before, cpu_us(lambda: lockstep_work(cfg, n, True), n))
        after = min(after, cpu_us(lambda: lockstep_work(cfg, n, False), n))
    rows.append({"case": "lockstep plant: step + encode + batch", "before_us": before, "after_us": after,
                 "same_numbers": None})
    res = {"samples": n, "repeat": args.repeat, "rows": rows, "host": host(), "load_before": load_before[0],
           "plant_us_per_sample": {"before": rows[0]["before_us"], "after": rows[0]["after_us"]},
           "lockstep_plant_us_per_sample": {"before": before, "after": after}}
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"plant CPU per sample (us, process_time, best of {args.repeat}; {n} samples), before (frozen in "
          "tests/test_plant_pinned.py) and after, in one run")
    print(table([("case", "before", "after", "x faster", "same bits")]
                + [(r["case"], f"{r['before_us']:.1f}", f"{r['after_us']:.1f}", f"{r['before_us'] / r['after_us']:.1f}",
                    {True: "yes", False: "NO", None: "-"}[r["same_numbers"]]) for r in rows]))
    h = res["host"]
    print(f"host: {h['cpus']} CPUs, load {load_before[0]:.2f} before, {h['loadavg_1m']:.2f} after, Python "
          f"{h['python']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
