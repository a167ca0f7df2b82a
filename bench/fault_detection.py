"""The fault detector (twinsync.monitor.fault) over seeds: per scenario and architecture, the detection latency
after the fault (median, worst), the missed detections and the false detections per hour (pooled), from the
in-process experiment (``run_experiment``, the path of ``twinsync experiment``).

For the actuator fault it also prints, per seed, the noncentrality lambda(T) = sum nu_k^2 / S_k of the fault's own
signature in the identified model's innovations over the first T s (the model run on u - theta_stuck, through the
steady filter): what even a test that knew the fault's onset and shape could see (a one-sided test at a false rate
alpha needs lambda >~ (z_alpha + z_beta)^2, ~ 33 for 1/h at 100 Hz with 90 % power).
A script, not a test: no assertions.

    .venv/bin/python bench/fault_detection.py [--seeds 30] [--steps-arch kalman]
"""

from __future__ import annotations

import argparse
import statistics

from twinsync.config import load_config
from twinsync.plant.loop import LocalLoop, simulate
from twinsync.studies.experiment import run_experiment
from twinsync.studies.model_cache import cached_model
from twinsync.twins import ARCHITECTURES, TwinContext
from twinsync.twins import linear2 as lin
from twinsync.twins.noise_model import noise_fit_of

FAULTS = ("actuator-stuck", "actuator-gain", "mass", "sensor-bias")


def stuck_lambda(cfg, model, trace, horizons_s=(1.0, 2.0, 3.0)) -> list[float]:
    """lambda(T) of the stuck gear's signature in the innovations (module docstring), for each T."""
    m = lin.Coeffs.of(model)
    fit = noise_fit_of(TwinContext.of_run(cfg, model))
    st = (0.0, 0.0, fit.r, 0.0, 0.0, 1.0)
    for _ in range(5000):  # the steady filter
        st = lin.update(lin.predict(st, 0.0, m, fit.q), 0.0, m, fit.r)
    k0 = round(cfg.faults[0].t_s / cfg.plant.Ts)
    theta = float(trace.u[k0 - 1])
    x0 = x1 = lam = 0.0
    s, out, n = st, [], round(max(horizons_s) / cfg.plant.Ts)
    for k in range(k0, min(k0 + n, len(trace.u))):
        x0, x1 = lin.advance(x0, x1, theta - float(trace.u[k]), m)
        pr = lin.predict(s, 0.0, m, fit.q)
        S = m.c0 * (pr[2] * m.c0 + pr[3] * m.c1) + m.c1 * (pr[4] * m.c0 + pr[5] * m.c1) + fit.r
        y = m.c0 * x0 + m.c1 * x1
        lam += (y - (m.c0 * pr[0] + m.c1 * pr[1])) ** 2 / S
        s = lin.update(pr, y, m, fit.r)
        out.append(lam)
    return [out[min(len(out), round(h / cfg.plant.Ts)) - 1] for h in horizons_s]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--steps-arch", default="kalman", help="the architecture(s) of the 10-minute steps run "
                                                           "(comma-separated, or all)")
    a = ap.parse_args()
    archs = tuple(ARCHITECTURES)
    steps_archs = archs if a.steps_arch == "all" else tuple(a.steps_arch.split(","))
    for name in (*FAULTS, "steps-10min"):
        path = f"configs/{'fault-' + name if name in FAULTS else name}.toml"
        rows: dict[str, list] = {}
        lams = []
        for seed in range(a.seeds):
            cfg = load_config(path, {"seed": seed})
            model, _, _ = cached_model(cfg)
            trace = simulate(LocalLoop.of_run(cfg), cfg.n_samples)
            res = run_experiment(cfg, model, archs if name in FAULTS else steps_archs, trace=trace)
            for arch, m in res.metrics.items():
                rows.setdefault(arch, []).append(m)
            if name == "actuator-stuck":
                lams.append(stuck_lambda(cfg, model, trace))
        print(f"== {path}, seeds 0-{a.seeds - 1}")
        for arch, ms in rows.items():
            hours = sum(m.fault_free_hours for m in ms)
            false = sum(m.false_detections for m in ms)
            text = f"  {arch:16s} false {false} in {hours:.2f} h ({false / hours:.3g}/h)"
            if "detection_latency_s" in ms[0]:
                lat = [m.detection_latency_s for m in ms if m.detection_latency_s is not None]
                within = sum(v <= 1.0 for v in lat)
                text += (f"; latency median {statistics.median(lat):.2f} s, worst {max(lat):.2f} s" if lat else "")
                text += f"; missed {len(ms) - len(lat)}/{len(ms)}; within 1 s {within}/{len(ms)}"
            print(text)
        if lams:
            for i, h in enumerate((1, 2, 3)):
                v = sorted(x[i] for x in lams)
                print(f"  stuck signature lambda({h} s): median {statistics.median(v):.1f}, max {v[-1]:.1f}, "
                      f"seeds >= 33: {sum(x >= 33 for x in v)}/{len(v)}")


if __name__ == "__main__":
    main()
