"""Monte-Carlo benchmark of the CoM estimators on simulated flights with drawn variations.

Each run flies Experiment 1's hover (``hover-com``) with variations drawn from its own seed
(spawned from ``--seed``, so the table does not depend on scheduling), builds the log in memory
exactly as the MCAP writer would lay it out, and runs every estimator on it. Variations
(``--vary``):

- ``payload``: mass U(0.1, 0.4) kg at x, y U(-0.15, 0.15) m on the top surface (z = -0.121 m);
- ``noise``: gyro noise x logU(0.5, 10) (accelerometer noise scaled alike);
- ``inertia``: the estimators' J_hat off by U(-30 %, +30 %) per axis;
- ``thrust-scale``: the thrusters produce U(0.95, 1.05) times their command;
- ``time-offset``: the IMU's timestamps late by U(0, 10) ms against the actuator streams;

and the model errors of the true plant of :mod:`cubelog.compare.disturbances` (``inertia-true``,
``thrust-gains``, ``torque-bias``, ``gyro-bias``, ``lag``, ``servo-offset``, ``time-jitter``),
which ``--disturbances realistic`` draws all together with ``thrust-scale`` and ``time-offset``.

Every estimator replays each run WITHOUT the truth (as on a real flight); the bench scores it
against the truth it knows (:mod:`cubelog.compare.bench_scores`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cubelog.compare.bench_scores import dither_start_ns, run_scores
from cubelog.compare.disturbances import PLANT_DISTURBANCES, draw_plant_errors, flat_plant_errors
from cubelog.errors import ConfigError
from cubelog.model.params import PlantErrors

DEFAULT_VARY = ("payload", "noise", "inertia", "thrust-scale", "time-offset")
"""What ``--vary`` draws when not given."""

VARIATIONS = DEFAULT_VARY + PLANT_DISTURBANCES


def parse_vary(text: str | None) -> tuple[str, ...]:
    """``"payload,noise"`` -> the variation names (:data:`DEFAULT_VARY` when None, every one
    for ``all``).

    Raises:
        ConfigError: For an unknown name.
    """
    if text is None or text.strip() == "":
        return DEFAULT_VARY
    if text.strip() == "all":
        return VARIATIONS
    names = tuple(v.strip() for v in text.split(",") if v.strip())
    for v in names:
        if v not in VARIATIONS:
            raise ConfigError("--vary", f"unknown variation {v!r} (known: {', '.join(VARIATIONS)})")
    return names


@dataclass(frozen=True)
class RunSpec:
    """One Monte-Carlo run: its index, seed and drawn variations (``plant_errors``: the true
    plant's model errors)."""

    run: int
    seed: int
    payload_mass: float
    payload_x: float
    payload_y: float
    noise_scale: float
    j_hat_scale: tuple[float, float, float]
    thrust_scale: float
    time_offset_ms: float
    plant_errors: PlantErrors = dataclasses.field(default_factory=PlantErrors)


def draw_runs(runs: int, seed: int, vary: tuple[str, ...]) -> list[RunSpec]:
    """The runs' variations, drawn reproducibly from ``seed``."""
    specs = []
    for i, child in enumerate(np.random.SeedSequence(seed).spawn(runs)):
        rng = np.random.default_rng(child)
        u = rng.uniform(size=8)
        pay = "payload" in vary
        specs.append(
            RunSpec(
                run=i,
                seed=int(rng.integers(0, 2**31 - 1)),
                payload_mass=0.1 + 0.3 * u[0] if pay else 0.2,
                payload_x=-0.15 + 0.3 * u[1] if pay else 0.184,
                payload_y=-0.15 + 0.3 * u[2] if pay else 0.0,
                noise_scale=math.exp(math.log(0.5) + (math.log(10) - math.log(0.5)) * u[3])
                if "noise" in vary
                else 1.0,
                j_hat_scale=tuple(float(0.7 + 0.6 * x) for x in u[4:7])  # type: ignore[arg-type]
                if "inertia" in vary
                else (1.0, 1.0, 1.0),
                thrust_scale=0.95 + 0.1 * u[7] if "thrust-scale" in vary else 1.0,
                time_offset_ms=float(rng.uniform(0.0, 10.0)) if "time-offset" in vary else 0.0,
                plant_errors=draw_plant_errors(child.spawn(1)[0], vary),
            )
        )
    return specs


@dataclasses.dataclass
class Flight:
    """One bench run flown: its log, the estimators' parameters and inputs, and the truth."""

    log: Any  # FlightLog
    params: Any  # Params the estimators get (J_hat scaled by the run's j_hat_scale)
    inputs: Any  # ReplayInputs
    truth: Any  # (3,) true CoM, m
    inertia: Any  # (3, 3) true inertia about the true CoM, kg m^2
    crashed: bool
    sim_s: float


def fly(spec: RunSpec, duration: float) -> Flight:
    """Fly one bench run (hover-com with the run's payload, noise and model errors)."""
    import time

    from cubelog.log.flightlog import FlightLog
    from cubelog.model.params import Params
    from cubelog.parsers.base import ParsedLog
    from cubelog.replay.inputs import build_inputs
    from cubelog.sim.logs import sim_meta, sim_topics
    from cubelog.sim.scenario import Payload, builtin
    from cubelog.sim.simulate import simulate

    base = builtin("hover-com")
    p = base.params
    sensors = dataclasses.replace(
        p.sensors,
        gyro_noise=p.sensors.gyro_noise * spec.noise_scale,
        accel_noise=p.sensors.accel_noise * spec.noise_scale,
    )
    vehicle = dataclasses.replace(p.vehicle, thrust_scale=spec.thrust_scale)
    sc = dataclasses.replace(
        base,
        seed=spec.seed,
        duration=duration,
        payload=Payload(spec.payload_mass, (spec.payload_x, spec.payload_y, -0.121)),
        imu_time_offset=spec.time_offset_ms * 1e-3,
        params=dataclasses.replace(p, sensors=sensors, vehicle=vehicle),
        plant_errors=spec.plant_errors,
    )
    t0 = time.perf_counter()
    result = simulate(sc)
    sim_s = time.perf_counter() - t0
    topics = {t.name: t for t in sim_topics(result)}
    log = FlightLog.from_parsed(
        ParsedLog(f"bench-run-{spec.run}", "memory", topics, sim_meta(result))
    )
    jx, jy, jz = (j * s for j, s in zip(p.esc.j_hat, spec.j_hat_scale, strict=True))
    est_params = dataclasses.replace(
        Params(), esc=dataclasses.replace(p.esc, j_hat=(jx, jy, jz)), vehicle=p.vehicle
    )
    inputs = build_inputs(log, est_params)
    return Flight(
        log,
        est_params,
        inputs,
        np.asarray(result.mass.com),
        np.asarray(result.mass.inertia),
        bool(result.crashed),
        sim_s,
    )


def run_one(spec: RunSpec, estimators: list[str], duration: float) -> list[dict[str, Any]]:
    """Fly one run and score every estimator on it (one row per estimator)."""
    from cubelog.compare.metrics import estimator_metrics
    from cubelog.replay.run import replay

    f = fly(spec, duration)
    log, est_params, inputs, truth = f.log, f.params, f.inputs, f.truth
    rows = []
    spec_cols = dataclasses.asdict(spec)
    spec_cols.pop("plant_errors")
    spec_cols.update(flat_plant_errors(spec.plant_errors))
    for name in estimators:
        res = replay(log, name, est_params, inputs=inputs, params_origin="bench", truth="none")
        m = estimator_metrics(res, truth)
        row: dict[str, Any] = {
            **spec_cols,
            "estimator": name,
            "crashed": f.crashed,
            "sim_s": f.sim_s,
        }
        t0 = int(res.trace.time_ns[0]) if len(res.trace.time_ns) else 0
        start_ns = dither_start_ns(res.summary, t0, inputs.time_ns[inputs.active])
        row.update(run_scores(res.summary, res.trace.time_ns, res.trace.com, truth, start_ns))
        row["j_hat_scale"] = list(spec.j_hat_scale)
        for key in (
            "error_norm_mm",
            "rms_after_convergence_mm",
            "convergence_s",
            "peak_error_mm",
            "us_per_sample",
        ):
            row[key] = m[key]
        for i, a in enumerate("xyz"):
            err = m["error_mm"]
            row[f"error_mm_{a}"] = None if err is None else err[i]
            row[f"com_true_{a}"] = float(truth[i])
        rows.append(row)
    return rows


def bench(
    runs: int,
    seed: int,
    vary: tuple[str, ...],
    estimators: list[str],
    duration: float = 150.0,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    runner: Callable[[Callable[[Any], Any], list[Any]], Iterator[Any]] | None = None,
) -> tuple[Any, Any]:
    """Run the Monte-Carlo benchmark.

    ``runner(fn, items)`` (for example :func:`cubelog.batch.engine.map_values` bound to an
    engine) runs the runs and yields their rows as they finish; without it, a local process
    pool of ``workers`` does.

    Returns:
        (per-run table, summary table) as pandas DataFrames; the summary has, per estimator,
        the median and 90th percentile of each metric and the number of runs that converged.
    """
    import pandas as pd

    specs = draw_runs(runs, seed, vary)
    workers = workers or min(runs, os.cpu_count() or 1)
    rows: list[dict[str, Any]] = []
    if runner is not None:
        job = functools.partial(run_one, estimators=estimators, duration=duration)
        for done, got in enumerate(runner(job, specs), 1):
            rows.extend(got)
            if progress:
                progress(done, runs)
    elif workers <= 1:
        for i, spec in enumerate(specs):
            rows.extend(run_one(spec, estimators, duration))
            if progress:
                progress(i + 1, runs)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(run_one, s, estimators, duration) for s in specs]
            for done, fut in enumerate(as_completed(futures), 1):
                rows.extend(fut.result())
                if progress:
                    progress(done, runs)
    table = pd.DataFrame(rows).sort_values(["run", "estimator"], kind="stable")
    table = table.reset_index(drop=True)
    metrics = [
        "error_norm_mm",
        "rms_after_convergence_mm",
        "convergence_s",
        "peak_error_mm",
        "us_per_sample",
    ]
    summary_rows = []
    for name, grp in table.groupby("estimator", sort=False):
        row: dict[str, Any] = {
            "estimator": name,
            "runs": len(grp),
            "converged": int(grp["convergence_s"].notna().sum()),
        }
        for mname in metrics:
            vals = pd.to_numeric(grp[mname], errors="coerce")
            row[f"{mname}_median"] = float(vals.median()) if vals.notna().any() else None
            row[f"{mname}_p90"] = float(vals.quantile(0.9)) if vals.notna().any() else None
        summary_rows.append(row)
    summary = pd.DataFrame(summary_rows).set_index("estimator")
    return table, summary


def write_tables(table: Any, summary: Any, out: Path) -> list[Path]:
    """Write the per-run and summary tables as Parquet and CSV into folder ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    flat = table.copy()
    flat["j_hat_scale"] = flat["j_hat_scale"].map(lambda v: " ".join(f"{x:.4f}" for x in v))
    paths = [out / "runs.parquet", out / "runs.csv", out / "summary.parquet", out / "summary.csv"]
    flat.to_parquet(paths[0])
    flat.to_csv(paths[1], index=False)
    summary.to_parquet(paths[2])
    summary.to_csv(paths[3])
    return paths
