"""Why ``ident`` is built the way it is: its design choices undone one at a time, on bench flights.

On the flights of ``cubelog bench --disturbances realistic`` (hover-com, every model error of
the bench drawn together, with the default payload and noise variations; the same runs as the
bench for the same ``--seed``), the identification estimator is run three ways on each flight:

- ``two_steps_8hz``: the thrust gains from the force balance first, then the CoM from the torque
  balance (``joint_rounds=0``), with the 8 Hz low-pass (the estimator before the joint fit);
- ``joint_8hz``: the joint fit of both balances, with the 8 Hz low-pass;
- ``joint``: the joint fit with the 2 Hz low-pass (``IDENT_LOWPASS_HZ``): the estimator as
  shipped.

For each: the 95th percentile and the largest final error per axis (mm), the fraction of
flight-axes whose 95 % interval holds the truth, and the median of J's estimate over its true
value per axis (gyro noise differentiated into J dw attenuates J). Prints a table, then one
JSON line last.

Usage: ``python benchmarks/ident_variants.py [--runs 100] [--seed 1]`` (100 runs: 33 minutes on
the 2-core machine while it was shared with other work).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from cubelog.replay.ident import JOINT_ROUNDS, IdentEstimator
from cubelog.replay.ident_data import IDENT_LOWPASS_HZ

VARIANTS = ("two_steps_8hz", "joint_8hz", "joint")


def estimator(name: str) -> IdentEstimator:
    """The identification estimator of variant ``name``."""
    return IdentEstimator(
        corner_hz=8.0 if name in ("two_steps_8hz", "joint_8hz") else IDENT_LOWPASS_HZ,
        joint_rounds=0 if name == "two_steps_8hz" else JOINT_ROUNDS,
    )


def main() -> None:
    """Run the variants and print the table and the JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    from cubelog.compare.bench import draw_runs, fly, parse_vary
    from cubelog.compare.disturbances import REALISTIC

    specs = draw_runs(args.runs, args.seed, parse_vary("payload,noise," + ",".join(REALISTIC)))
    err: dict[str, list[np.ndarray]] = {v: [] for v in VARIANTS}
    ci: dict[str, list[np.ndarray]] = {v: [] for v in VARIANTS}
    jratio: dict[str, list[np.ndarray]] = {v: [] for v in VARIANTS}
    for k, spec in enumerate(specs):
        f = fly(spec, 150.0)
        j_true = np.diag(np.asarray(f.inertia))
        for v in VARIANTS:
            out = estimator(v).run(f.inputs, f.params)
            err[v].append(np.abs(out.trace.com[-1] - f.truth) * 1000)
            ci[v].append(out.trace.internals["ci95"][-1] * 1000)
            jratio[v].append(np.asarray(out.details["inertia_diag"]) / j_true)
        print(f"\r{k + 1}/{len(specs)} flights", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    result: dict[str, object] = {"runs": args.runs, "seed": args.seed}
    print(
        f"{'variant':<15}{'p95 error x, y, z (mm)':>26}{'max error x, y, z (mm)':>26}"
        f"{'coverage95':>12}{'J / true J (median)':>24}"
    )
    for v in VARIANTS:
        e, c, j = np.array(err[v]), np.array(ci[v]), np.array(jratio[v])
        p95 = np.percentile(e, 95, axis=0)
        mx = e.max(axis=0)
        cov = float(np.mean(e <= c))
        jm = np.median(j, axis=0)
        print(
            f"{v:<15}{', '.join(f'{x:.2f}' for x in p95):>26}"
            f"{', '.join(f'{x:.2f}' for x in mx):>26}{cov:>12.3f}"
            f"{', '.join(f'{x:.2f}' for x in jm):>24}"
        )
        result[v] = {
            "p95_error_mm": [round(float(x), 3) for x in p95],
            "max_error_mm": [round(float(x), 3) for x in mx],
            "coverage95": round(cov, 3),
            "j_over_true_median": [round(float(x), 3) for x in jm],
        }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
