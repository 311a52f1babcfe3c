"""Number and vector formatting of the verbs' tables (millimetres, intervals)."""

from __future__ import annotations

from typing import Any


def fmt_com_ci(com: Any, ci: Any) -> str:
    """``[+17.51 ±0.62, ...]``: the estimate in mm with its 95 % half-width where it has one."""
    if com is None:
        return "-"
    ci = ci or [None, None, None]
    parts = []
    for c, h in zip(com, ci, strict=True):
        if c is None:
            parts.append("n/a")
        else:
            parts.append(f"{1000 * c:+.2f}" + ("" if h is None else f" ±{h:.2f}"))
    return "[" + ", ".join(parts) + "]"


def fmt_vec_mm(v: Any) -> str:
    if v is None:
        return "-"
    return "[" + ", ".join("n/a" if x is None else f"{1000 * x:+.2f}" for x in v) + "] mm"


def num(v: Any, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)
