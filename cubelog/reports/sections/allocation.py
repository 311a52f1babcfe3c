"""The allocation replay section: the residuals of the allocation rerun on the logged desired
wrench against the logged commands, and the saturation intervals."""

from __future__ import annotations

from typing import TYPE_CHECKING

from cubelog.reports.data import ReportParts
from cubelog.reports.sections.formatting import SECTION_TITLES, capped, fmt
from cubelog.reports.spec import Block, Section, Table, Text

if TYPE_CHECKING:
    from cubelog.replay.allocation import AllocationReplay


def allocation_section(data: ReportParts) -> Section | None:
    """The allocation section (a warning when the log cannot rerun it; None without a log)."""
    a: AllocationReplay | None = data.allocation
    if a is None:
        if data.log is None:
            return None
        return Section(
            "allocation",
            SECTION_TITLES["allocation"],
            [
                Text(
                    "Allocation replay not possible: the log lacks the desired wrench "
                    "(wrench_des) or the actuator commands (thrust_cmd, servo_cmd).",
                    "warn",
                )
            ],
        )
    rows = [
        ["samples", str(a.samples)],
        ["thrust max |difference|", f"{a.thrust_max_diff:.3g} N"],
        ["thrust RMS difference", f"{a.thrust_rms_diff:.3g} N"],
        ["servo max |difference|", f"{a.servo_max_diff:.3g} rad"],
        ["servo RMS difference", f"{a.servo_rms_diff:.3g} rad"],
        [
            "servo saturated",
            f"{len(a.servo_saturated)} interval(s), "
            f"{sum(b - c for c, b in a.servo_saturated):.2f} s",
        ],
        [
            "thrust saturated",
            f"{len(a.thrust_saturated)} interval(s), "
            f"{sum(b - c for c, b in a.thrust_saturated):.2f} s",
        ],
    ]
    blocks: list[Block] = [
        Text(
            "The sequential allocation rerun on the logged desired wrench, compared with the "
            "logged actuator commands (residual = rerun − logged)."
        ),
        Table(["residual", "value"], rows, title="Allocation residuals"),
    ]
    ivs = [
        ["servo", fmt(s, ".3f"), fmt(e, ".3f"), fmt(e - s, ".3f")] for s, e in a.servo_saturated
    ] + [["thrust", fmt(s, ".3f"), fmt(e, ".3f"), fmt(e - s, ".3f")] for s, e in a.thrust_saturated]
    if ivs:
        ivs, more = capped(ivs, "intervals")
        blocks.append(
            Table(
                ["saturated", "from (s)", "to (s)", "length (s)"],
                ivs,
                title="Saturation intervals (time since the wrench's first sample)",
                caption=more,
            )
        )
    return Section("allocation", SECTION_TITLES["allocation"], blocks)
