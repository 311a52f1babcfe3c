"""The flight summary section: the log (file, format, duration, start, signals, whether replay
is possible), its topics, the reader's damage report and warnings, and the signal sources;
without a log, the saved results given."""

from __future__ import annotations

from cubelog.log.mapping import CANONICAL
from cubelog.reports.data import ReportParts
from cubelog.reports.sections.formatting import (
    SECTION_TITLES,
    capped,
    fmt,
    fmt_start,
    replay_missing_text,
)
from cubelog.reports.sections.timebase import log_duration
from cubelog.reports.spec import Section, Table, Text


def summary_section(data: ReportParts) -> Section:
    """The flight summary section (always present: without a log it lists the inputs)."""
    sec = Section("summary", SECTION_TITLES["summary"])
    b = sec.blocks
    for note in data.notes:
        b.append(Text(note, "note"))
    log = data.log
    if log is None:
        rows = [["replays", ", ".join(r.estimator for r in data.replays) or "–"]]
        for name in ("comparison", "bench", "sweep"):
            df = getattr(data, name)
            rows.append([f"{name} table", "–" if df is None else f"{len(df)} rows"])
        b.append(Text("No flight log was given; the report shows saved results only."))
        b.append(Table(["item", "value"], rows, title="Inputs"))
        for r in data.replays:
            src = r.details.get("log")
            if src:
                b.append(Text(f"{r.estimator} replay of {src} ({r.details.get('format', '?')})"))
        return sec
    stats = log.topic_stats()
    missing = [] if data.replays else log.missing_for_replay()  # a vehicle may need fewer
    signals = log.available_signals()
    rows = [
        ["file", str(log.path)],
        ["format", log.format],
        ["duration", f"{log_duration(log):.3f} s"],
        ["start", fmt_start(log.start_ns)],
        ["topics", f"{len(stats)} ({sum(s.count for s in stats)} messages)"],
        ["signals", ", ".join(signals) or "none"],
        [
            "replay",
            "possible" if not missing else "not possible (missing: " + ", ".join(missing) + ")",
        ],
    ]
    scen = log.meta.metadata.get("cubelog.scenario")
    if scen:
        keys = ("name", "seed", "esc", "crashed")
        rows.append(["scenario", ", ".join(f"{k}={scen[k]}" for k in keys if k in scen)])
    b.append(Table(["item", "value"], rows, title="Log"))
    if missing:
        b.append(Text(replay_missing_text(missing), "warn"))
    trows = [
        [
            s.name,
            s.type,
            str(s.count),
            fmt(s.rate_hz, ".1f"),
            fmt(s.start_s, ".2f"),
            fmt(s.end_s, ".2f"),
        ]
        for s in stats
    ]
    trows, more = capped(trows, "topics")
    b.append(
        Table(
            ["topic", "type", "count", "rate (Hz)", "start (s)", "end (s)"],
            trows,
            title="Topics",
            caption=more,
        )
    )
    d = log.damage
    if d.ok and not d.warnings:
        b.append(Text("The reader found no damage."))
    else:
        drows = [
            ["bad frames", str(d.bad_frames)],
            ["bytes skipped", str(d.bytes_skipped)],
            ["truncated", "yes" if d.truncated else "no"],
            ["unsorted topics", ", ".join(d.unsorted_topics) or "–"],
        ]
        b.append(Table(["damage", "value"], drows, title="Damage"))
    if d.warnings:
        wrows, more = capped([[w] for w in d.warnings], "warnings")
        b.append(Table(["warning"], wrows, title=f"Warnings ({len(d.warnings)})", caption=more))
    srcs = [[n, CANONICAL[n][1], s.source] for n, s in signals.items()]
    if srcs:
        b.append(Table(["signal", "unit", "source"], srcs, title="Signal sources"))
    return sec
