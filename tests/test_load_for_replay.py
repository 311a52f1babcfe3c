"""load_for_replay: a replay decodes the topics it uses, the others when first asked for, and
every signal is the one the full read gives."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cubelog.log.flightlog import REPLAY_SIGNALS, load, load_for_replay
from cubelog.replay.inputs import build_inputs, replay_signals
from cubelog.replay.run import params_for_log, replay

LATER = ("/actuators/servo_command", "/control/wrench_desired", "/esc/com_estimate")
"""Topics of the stand-ins and of --check: a plain replay of a full log does not decode them."""


def _same_signal(a, b) -> None:  # type: ignore[no-untyped-def]
    assert (a is None) == (b is None)
    if a is None:
        return
    assert a.source == b.source
    np.testing.assert_array_equal(a.time_ns, b.time_ns)
    np.testing.assert_array_equal(a.values, b.values)


def test_replay_signals_follow_the_options() -> None:
    plain = replay_signals()
    assert "com_est" not in plain and "servo_cmd" not in plain and "wrench_des" not in plain
    assert "com_true" in plain
    assert "com_est" in replay_signals(check=True)
    assert "servo_cmd" in replay_signals(servo="model")
    assert "com_true" not in replay_signals(truth_from_log=False)


def test_the_rest_is_decoded_on_demand_and_equals_the_full_read(hover_mcap: Path) -> None:
    lazy = load_for_replay(hover_mcap, signals=replay_signals())
    for topic in LATER:
        assert topic not in lazy.topics
        assert topic in lazy.undecoded  # still listed: the log has it
    full = load(hover_mcap)
    for name in REPLAY_SIGNALS:
        _same_signal(lazy.signal(name), full.signal(name))
    for topic in LATER:  # asked for above: decoded now, no longer listed as undecoded
        assert topic in lazy.topics and topic not in lazy.undecoded
        np.testing.assert_array_equal(lazy.topics[topic].time_ns, full.topics[topic].time_ns)


def test_check_replay_equals_the_one_on_the_whole_read(hover_mcap: Path) -> None:
    """--check asks for the onboard estimate, which the first read left out."""
    lazy = load_for_replay(hover_mcap, signals=replay_signals())
    whole = load_for_replay(hover_mcap)  # every replay topic at once, as before
    a, b = replay(lazy, "esc", check=True), replay(whole, "esc", check=True)
    assert a.summary == b.summary
    assert a.summary["check_max_diff_m"] <= 1e-6
    np.testing.assert_array_equal(a.trace.com, b.trace.com)


def test_dither_from_the_force_command_decoded_when_the_topic_is_missing(
    hover_result, tmp_path: Path  # type: ignore[no-untyped-def]
) -> None:
    """A log without /esc/dither: the force command it is rebuilt from is decoded on demand,
    and the inputs equal those of the full read."""
    from cubelog.sim.logs import sim_meta, sim_topics, write_topics

    path = tmp_path / "no-dither.mcap"
    topics = [t for t in sim_topics(hover_result) if t.name != "/esc/dither"]
    write_topics(path, "mcap", topics, sim_meta(hover_result))
    lazy = load_for_replay(path, signals=replay_signals())
    assert "/control/wrench_desired" not in lazy.topics
    full = load(path)
    params, _ = params_for_log(full)
    a, b = build_inputs(lazy, params), build_inputs(full, params)
    assert a.sources == b.sources
    assert a.sources["dither"] == "reconstructed from wrench_des force"
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)


def test_a_log_replay_cannot_use_is_read_whole(real_dir: Path) -> None:
    """A real robot log without the replay's inputs falls back to the full read (so the error
    names what is missing from everything the log has)."""
    path = real_dir / "mcap" / "nav2_turtlebot.mcap"
    if not path.exists():
        pytest.skip("nav2_turtlebot.mcap is not available")
    lazy = load_for_replay(path, signals=replay_signals())
    full = load(path)
    assert sorted(lazy.topics) == sorted(full.topics)
    assert lazy.missing_for_replay() == full.missing_for_replay()


@pytest.fixture(scope="module")
def short_flight():  # type: ignore[no-untyped-def]
    """A 40 s hover-com flight (seed 1)."""
    from cubelog.sim.scenario import builtin
    from cubelog.sim.simulate import simulate

    return simulate(dataclasses.replace(builtin("hover-com"), seed=1, duration=40.0))


@pytest.mark.parametrize("fmt", ["ros2", "ros1", "parquet", "csv"])
def test_every_writer_format_decodes_the_check_topic_on_demand(
    fmt: str, short_flight, tmp_path: Path  # type: ignore[no-untyped-def]
) -> None:
    """Each reader lists the topics it was told to leave out (ParsedLog.undecoded), so the
    onboard estimate of --check is found on demand in every format cubelog writes."""
    from cubelog.sim.logs import write_sim_log

    path = tmp_path / f"flight-{fmt}"
    write_sim_log(short_flight, path, fmt)
    lazy = load_for_replay(path, signals=replay_signals())
    assert "/esc/com_estimate" not in lazy.topics
    assert "/esc/com_estimate" in lazy.undecoded
    whole = load_for_replay(path)
    a, b = replay(lazy, "esc", check=True), replay(whole, "esc", check=True)
    assert a.summary == b.summary
    assert a.summary["check_max_diff_m"] <= 1e-6
