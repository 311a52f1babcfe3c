"""The report's fast paths give the numbers of the plain ones they replace, on real logs and a
simulated flight: building signals from topics, holding signals on a clock, the allocation
rerun, and the report document itself (every table cell and every figure's arrays)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cubelog.log import load
from cubelog.log.flightlog import FlightLog, hold
from cubelog.log.mapping import (
    CANONICAL,
    QUAT_NORM_TOL,
    QUATERNION_SIGNALS,
    convert_values,
    unit_quaternions,
)
from cubelog.reports import collect
from cubelog.reports.content import build_document
from cubelog.reports.spec import Document

REAL_LOGS = (
    "ulog/sample.ulg",
    "dataflash/test.BIN",
    "tlog/small.tlog",
    "ros1/ardrone_imu.bag",
    "mcap/nav2_turtlebot.mcap",
)


def _plain_resolve_source(
    src: Any, name: str, topics: Any, notes: Any = None, vehicle: Any = None
) -> Any:
    """``resolve_source`` as it was: a mask over every row, one stacked array,
    ``values * scale + offset``, then the conversion and the vehicle's curve (for an
    autopilot's outputs); a fresh time array per signal."""
    from cubelog.log.mapping import Signal, _candidates, through_vehicle

    if src.through != "none" and vehicle is None:
        return None
    for topic in _candidates(src, topics):
        if src.frame_id is not None and topic.frame_id != src.frame_id:
            continue
        present = [f in topic.columns for f in src.fields]
        if not (any(present) if src.through != "none" else all(present)):
            continue
        if not all(k in topic.columns for k, _ in src.where):
            continue
        mask = np.ones(len(topic), dtype=bool)
        for k, v in src.where:
            mask &= np.asarray(topic.columns[k]) == v
        if not mask.any():
            continue
        n_rows = int(np.count_nonzero(mask))
        vals = np.column_stack(
            [
                np.asarray(topic.columns[f], dtype=np.float64)[mask]
                if ok
                else np.full(n_rows, np.nan)
                for f, ok in zip(src.fields, present, strict=True)
            ]
        )
        vals = convert_values(vals * np.asarray(src.scale) + np.asarray(src.offset), src.convert)
        if src.through != "none":
            converted = through_vehicle(vals, present, src, vehicle)
            if converted is None:
                continue
            vals = converted
        t = np.asarray(topic.time_ns)[mask]
        rejected = 0
        if name in QUATERNION_SIGNALS and vals.shape[1] == 4:
            good = unit_quaternions(vals)
            rejected = int(len(good) - np.count_nonzero(good))
            if rejected and notes is not None:
                notes.append(
                    f"{name} from {topic.name}: {rejected} of {len(good)} quaternion(s) are "
                    f"not unit (norm off by more than {QUAT_NORM_TOL:g}, e.g. all zero); "
                    "dropped"
                )
            if rejected == len(good):
                continue
            if rejected:
                t, vals = t[good], vals[good]
        return Signal(name, t, np.ascontiguousarray(vals), topic.name, src.describe(), rejected)
    return None


def _plain_signal(log: FlightLog, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    for src in log.mapping.signals.get(name, []):
        sig = _plain_resolve_source(src, name, log.topics, vehicle=log.vehicle)
        if sig is not None:
            return sig.time_ns, sig.values
    return None


def _plain_hold(t_src: np.ndarray, v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.clip(np.searchsorted(t_src, t, side="right") - 1, 0, len(t_src) - 1)
    return v[idx], t - t_src[idx]


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal shape, dtype and bits (NaN where NaN; -0.0 is not 0.0)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a.view(np.uint8), b.view(np.uint8)))
    return bool(np.array_equal(a, b))


@pytest.fixture(scope="module")
def hover(tmp_path_factory: pytest.TempPathFactory) -> FlightLog:
    """hover-com for 40 s: every replay signal, one clock for most of them."""
    from cubelog.sim.logs import write_sim_log
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    path = tmp_path_factory.mktemp("paths") / "hover.mcap"
    write_sim_log(simulate(dataclasses.replace(builtin("hover-com"), duration=40.0, seed=3)), path)
    return load(path)


@pytest.mark.parametrize("rel", REAL_LOGS)
def test_signals_equal_the_plain_build(real_dir: Path, rel: str) -> None:
    log = load(real_dir / rel)
    found = 0
    for name in CANONICAL:
        sig = log.signal(name)
        plain = _plain_signal(log, name)
        assert (sig is None) == (plain is None), name
        if sig is None or plain is None:
            continue
        found += 1
        assert _same(sig.time_ns, plain[0]), name
        assert _same(sig.values, plain[1]), name
    assert found >= 1, f"{rel}: no canonical signal, nothing compared"


def test_signals_equal_the_plain_build_on_a_simulated_log(hover: FlightLog) -> None:
    for name in CANONICAL:
        sig, plain = hover.signal(name), _plain_signal(hover, name)
        assert (sig is None) == (plain is None), name
        if sig is not None and plain is not None:
            assert _same(sig.time_ns, plain[0]) and _same(sig.values, plain[1]), name


def test_hold_equals_the_search(real_dir: Path, hover: FlightLog) -> None:
    gyro = hover.signal("gyro")
    assert gyro is not None
    t = gyro.time_ns
    pairs = []
    for name in ("thrust_cmd", "servo_cmd", "com_est", "accel", "gyro"):
        s = hover.signal(name)
        assert s is not None
        pairs.append((s.time_ns, s.values, t))
        pairs.append((s.time_ns, s.values, s.time_ns.copy()))  # the same clock, another array
        pairs.append((s.time_ns, s.values, t[::3]))
    # a clock with repeated stamps: the search holds the last of them, and so must hold
    dup = np.repeat(t[:500], 2)
    pairs.append((dup, np.arange(len(dup), dtype=np.float64)[:, None], dup))
    ulog = load(real_dir / "ulog/sample.ulg")
    a, g = ulog.signal("accel"), ulog.signal("gyro")
    if a is not None and g is not None:
        pairs.append((a.time_ns, a.values, g.time_ns))
    for t_src, v, tq in pairs:
        got, age = hold(t_src, v, tq)
        want, want_age = _plain_hold(t_src, v, tq)
        assert _same(got, want) and _same(age, want_age)


def test_allocation_equals_the_per_sample_allocation(hover: FlightLog) -> None:
    from cubelog.model.allocation import allocate, limits_array
    from cubelog.model.geometry import geo_array
    from cubelog.model.params import Params
    from cubelog.replay.allocation import _allocate_all, replay_allocation

    p = Params()
    w = hover.signal("wrench_des")
    sv = hover.signal("servo_meas")
    est = hover.signal("com_est")
    assert w is not None and sv is not None and est is not None
    n = 3000
    servo = _plain_hold(sv.time_ns, sv.values, w.time_ns[:n])[0]
    phat = _plain_hold(est.time_ns, est.values, w.time_ns[:n])[0]
    geo, lim = geo_array(p.vehicle), limits_array(p.vehicle)
    c1, c2, flags = _allocate_all(np.ascontiguousarray(w.values[:n]), phat, servo, geo, lim)
    for k in range(n):
        a, b, f = allocate(
            w.values[k, :3].copy(), w.values[k, 3:].copy(), phat[k].copy(), servo[k, 0],
            servo[k, 1], geo, lim,
        )  # fmt: skip
        assert _same(c1[k], a) and _same(c2[k], b) and flags[k] == f
    full = replay_allocation(hover, p)
    assert full is not None and full.samples == len(w)


def _fingerprint(doc: Document) -> list[Any]:
    """Every string and array of a document, in order (not its generation time)."""
    out: list[Any] = [doc.title, doc.subtitle]
    for sec in doc.sections:
        out.append((sec.id, sec.title))
        for b in sec.blocks:
            out.append(type(b).__name__)
            for f in dataclasses.fields(b):
                v = getattr(b, f.name)
                out.extend(_flat(v))
    return out


def _flat(v: Any) -> list[Any]:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return [x for f in dataclasses.fields(v) for x in _flat(getattr(v, f.name))]
    if isinstance(v, float):
        return [("float", v.hex())]
    if isinstance(v, np.ndarray):
        return [("array", v.dtype.str, v.shape, v.tobytes())]
    if isinstance(v, dict):
        return [x for k, val in v.items() for x in [k, *_flat(val)]]
    if isinstance(v, list | tuple):
        return [x for item in v for x in _flat(item)]
    return [v]


def test_report_document_equals_the_plain_paths(
    hover: FlightLog, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The report of a log equals the report made with the plain paths: signals built as
    before, holding by search, the CoM figure cut by masks, no shared time conversions."""
    import cubelog.log.flightlog as flightlog
    import cubelog.log.mapping as mapping
    import cubelog.reports.sections.com as com

    fast = _fingerprint(build_document(collect(load(hover.path))))

    monkeypatch.setattr(mapping, "resolve_source", _plain_resolve_source)
    monkeypatch.setattr(flightlog, "hold", _plain_hold)
    monkeypatch.setattr("cubelog.replay.inputs.hold", _plain_hold)
    monkeypatch.setattr("cubelog.replay.allocation.hold", _plain_hold)
    monkeypatch.setattr(com, "_from", lambda rel, since, ordered: rel >= since)
    plain = _fingerprint(build_document(collect(load(hover.path))))
    assert len(fast) == len(plain)
    for a, b in zip(fast, plain, strict=True):
        assert a == b


def test_robust_range_equals_the_plain_percentiles() -> None:
    """The CoM plots' y range (one partition, in place) equals the two plain percentiles."""
    from cubelog.reports.com_plot import robust_range

    def plain(values: list[np.ndarray], fixed: list[float]) -> tuple[float, float] | None:
        vals = [v[np.isfinite(v)] for v in values]
        vals = [v for v in vals if len(v)]
        if not vals and not fixed:
            return None
        both = np.concatenate(vals) if vals else np.empty(0)
        lo_hi = [*fixed]
        if len(both):
            lo_hi += [float(np.percentile(both, 1)), float(np.percentile(both, 99))]
        lo, hi = min(lo_hi), max(lo_hi)
        pad = max(0.08 * (hi - lo), 0.5)
        return lo - pad, hi + pad

    rng = np.random.default_rng(2)
    for n in (1, 2, 7, 1000, 100_001):
        for fixed in ([], [3.0]):
            vs = [rng.normal(size=n) * 10.0, rng.normal(size=n)]
            if n > 10:
                vs[1][::7] = np.nan
                vs[0][3] = np.inf
            before = [v.copy() for v in vs]
            assert robust_range(vs, fixed) == plain(vs, fixed)
            assert all(_same(v, b) for v, b in zip(vs, before, strict=True))  # inputs kept
    for fixed in ([], [3.0]):
        assert robust_range([np.full(4, np.nan)], fixed) == plain([np.full(4, np.nan)], fixed)


def _plain_envelope(t: np.ndarray, y: np.ndarray, buckets: int) -> tuple[np.ndarray, np.ndarray]:
    """``envelope`` as it was: a NaN mask of the whole trace decides the NaN-aware search."""
    tt = np.asarray(t, dtype=np.float64).ravel()
    yy = np.asarray(y, dtype=np.float64).ravel()
    n = len(yy)
    if n <= 2 * buckets:
        return tt, yy
    k = -(-n // buckets)
    full = n // k
    parts = []
    for start, stop in ((0, full * k), (full * k, n)):
        if stop <= start:
            continue
        seg = yy[start:stop].reshape(-1, min(k, stop - start))
        if np.isnan(seg).any():
            nan = np.isnan(seg)
            imin = np.argmin(np.where(nan, np.inf, seg), axis=1)
            imax = np.argmax(np.where(nan, -np.inf, seg), axis=1)
        else:
            imin, imax = np.argmin(seg, axis=1), np.argmax(seg, axis=1)
        base = start + np.arange(seg.shape[0]) * seg.shape[1]
        imin, imax = imin + base, imax + base
        parts.append(np.column_stack([np.minimum(imin, imax), np.maximum(imin, imax)]))
    idx = np.concatenate(parts).ravel()
    return tt[idx], yy[idx]


def test_envelope_equals_the_plain_nan_search(hover: FlightLog) -> None:
    """Downsampled traces (one compiled pass) equal the plain search's (a whole-trace NaN
    mask, argmin and argmax of each bucket), on a logged signal's columns (strided views) with
    and without NaN runs, in the last partial bucket too, drawn at a scale or not."""
    from cubelog.reports.spec import envelope

    gyro = hover.signal("gyro")
    assert gyro is not None
    t = (gyro.time_ns - gyro.time_ns[0]) * 1e-9
    cases: list[np.ndarray] = [gyro.values[:, i] for i in range(3)]
    holed = gyro.values[:, 0].copy()
    holed[1000:1003] = np.nan  # inside one bucket
    holed[5000:9000] = np.nan  # whole buckets of NaN
    holed[-1] = np.nan  # the last, partial bucket
    cases.append(holed)
    odd = gyro.values[:, 1].copy()
    odd[0:4] = [np.nan, np.inf, -np.inf, np.nan]  # NaN before infinities: argmin's ties
    odd[200:260] = 0.0
    odd[230] = -0.0  # equal minima: the first wins
    cases += [odd, np.full(len(t), np.nan), gyro.values[:, 2].copy()]  # contiguous too
    for y in cases:
        for buckets in (1, 7, 2000, 3001, len(t) // 2 - 1):
            got = envelope(t, y, buckets)
            want = _plain_envelope(t, y, buckets)
            assert _same(got[0], want[0]) and _same(got[1], want[1])
            for scale in (1.0, 1000.0, -2.5):  # drawn scaled: as if the trace were scaled first
                got = envelope(t, y, buckets, scale=scale)
                want = _plain_envelope(t, y * scale, buckets)
                assert _same(got[0], want[0]) and _same(got[1], want[1])


def test_allocation_split_over_cpus_equals_one_block(
    hover: FlightLog, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The allocation rerun cut into row blocks in threads gives the one-block numbers, and
    the report's allocation summary is the same either way."""
    import cubelog.replay.allocation as allocation
    from cubelog.model.allocation import limits_array
    from cubelog.model.geometry import geo_array
    from cubelog.model.params import Params

    p = Params()
    w, sv, est = hover.signal("wrench_des"), hover.signal("servo_meas"), hover.signal("com_est")
    assert w is not None and sv is not None and est is not None
    t = w.time_ns
    args = (
        np.ascontiguousarray(w.values),
        _plain_hold(est.time_ns, est.values, t)[0],
        _plain_hold(sv.time_ns, sv.values, t)[0],
        geo_array(p.vehicle),
        limits_array(p.vehicle),
    )
    n = len(t)
    one = (np.empty((n, 4)), np.empty((n, 2)), np.empty(n, dtype=np.int64))
    allocation._allocate_into(*args, *one)
    whole = allocation.replay_allocation(hover, p)
    monkeypatch.setattr(allocation, "PARALLEL_MIN_ROWS", 1000)
    monkeypatch.setattr(allocation, "_cpus", lambda: 3)  # uneven blocks, more than the cores
    split = allocation._allocate_all(*args)
    for a, b in zip(split, one, strict=True):
        assert _same(a, b)
    assert allocation.replay_allocation(hover, p) == whole


def test_topic_spans_equal_the_masked_search(hover: FlightLog) -> None:
    """A topic's first and last non-zero stamp, taken without a mask when none is zero, equal
    the masked search's; with zero stamps the masked search is kept."""
    from cubelog.log.flightlog import _span

    def plain(t: np.ndarray) -> tuple[int, int] | None:
        valid = t[t > 0]
        return None if len(valid) == 0 else (int(valid.min()), int(valid.max()))

    stamps = [topic.time_ns for topic in hover.topics.values()]
    zeroed = stamps[0].copy()
    zeroed[:10] = 0
    shuffled = stamps[0][::-1].copy()
    for t in [*stamps, zeroed, shuffled, np.zeros(5, dtype=np.int64), np.empty(0, np.int64)]:
        assert _span(t) == plain(t)


def test_allocation_beside_the_replays_equals_it_alone(hover: FlightLog) -> None:
    """The allocation rerun in its thread beside the estimators' replays gives what it gives
    alone, and the report's notes and the log's warnings are those of a run without it."""
    from cubelog.replay.allocation import replay_allocation

    both = collect(load(hover.path), estimators=("esc", "kf"))
    alone = load(hover.path)
    params = both.params
    assert params is not None and both.allocation is not None
    assert both.allocation == replay_allocation(alone, params)
    replays_only = collect(load(hover.path), estimators=("esc", "kf"), allocation=False)
    assert both.notes == replays_only.notes
    assert [r.summary for r in both.replays] == [r.summary for r in replays_only.replays]
    assert both.log is not None and replays_only.log is not None
    assert both.log.damage.warnings == replays_only.log.damage.warnings


class _LaterExecutor:
    """A stand-in for the flight section's thread: the work runs when its result is asked
    for, after every other section (the order the thread must not matter to)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def submit(self, fn: Any, *args: Any) -> Any:
        class _Later:
            def result(self) -> Any:
                return fn(*args)

        return _Later()

    def shutdown(self, wait: bool = True) -> None:
        pass


@pytest.mark.parametrize("rel", [*REAL_LOGS, None])
def test_document_with_the_flight_thread_equals_one_thread(
    real_dir: Path, hover: FlightLog, rel: str | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The report document with the flight figures drawn in a second thread equals the one
    drawn after every other section in one thread, warnings (e.g. dropped quaternions) and
    notes included, on real logs and the simulated flight."""
    import cubelog.reports.content as content

    path = hover.path if rel is None else real_dir / rel
    threaded = _fingerprint(build_document(collect(load(path))))
    monkeypatch.setattr(content, "ThreadPoolExecutor", _LaterExecutor)
    one = _fingerprint(build_document(collect(load(path))))
    assert len(threaded) == len(one)
    for a, b in zip(threaded, one, strict=True):
        assert a == b
