"""A :class:`~vtms_ecu.monitor.state.Snapshot` as text: the live screen and the plain line.

:func:`screen` lays the snapshot out for a terminal of ``width`` x ``height`` cells: every
line is cut to ``width - 1`` characters (a line that fills the last column would wrap on some
terminals and push the view down) and at most ``height`` lines come out, the least important
sections dropped first. Only single-width characters are used, so characters are cells.
:func:`plain_line` is one ``key=value`` line for a pipe or a log file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from .state import Snapshot, TempRow

__all__ = ["SPARK", "plain_line", "screen", "sparkline"]

#: Eight levels, lowest first (U+2581..U+2588); a gap (no value) is a space.
SPARK = "▁▂▃▄▅▆▇█"
_NAME_W = 26


def sparkline(values: Sequence[float], width: int) -> str:
    """The last values as ``width`` cells; each cell the mean of its share of the samples,
    scaled between the finite minimum and maximum (a flat line sits at the bottom)."""
    if width <= 0:
        return ""
    values = list(values)
    if not values:
        return " " * width
    cells: list[float] = []
    if len(values) <= width:
        cells = values
    else:
        for i in range(width):
            lo, hi = i * len(values) // width, (i + 1) * len(values) // width
            chunk = [v for v in values[lo:hi] if math.isfinite(v)]
            cells.append(sum(chunk) / len(chunk) if chunk else math.nan)
    finite = [v for v in cells if math.isfinite(v)]
    if not finite:
        return " " * width
    lo_v, hi_v = min(finite), max(finite)
    span = hi_v - lo_v
    out = []
    for v in cells:
        if not math.isfinite(v):
            out.append(" ")
        else:
            level = 0 if span <= 0 else round((v - lo_v) / span * (len(SPARK) - 1))
            out.append(SPARK[level])
    return "".join(out).rjust(width)


def _num(value: float | None, fmt: str = "7.1f") -> str:
    if value is None or not math.isfinite(value):
        return "--".rjust(len(format(0.0, fmt)))
    return format(value, fmt)


def _temp_line(row: TempRow, width: int) -> str:
    value = f"{_num(row.value)} {row.unit:<4s}"
    qual = f"{row.qualifier or '':<12s}"
    sigma = f"±{row.sigma:4.1f}" if row.sigma is not None else "     "
    head = f"{row.name[:_NAME_W]:<{_NAME_W}s} {value} {qual} {sigma} "
    spark_w = max(0, width - 1 - len(head) - 10)
    finite = [v for v in row.history if math.isfinite(v)]
    rng = f"{min(finite):4.0f}..{max(finite):<4.0f}" if finite and spark_w else ""
    return head + sparkline(row.history, spark_w) + (" " + rng if rng else "")


def screen(
    snap: Snapshot,
    width: int,
    height: int,
    title: str = "vtms-ecu monitor",
    header: Sequence[str] = (),
    log_lines: Sequence[str] = (),
) -> list[str]:
    """The view, at most ``height`` lines of at most ``width - 1`` characters."""
    span = snap.history_span_s
    span_text = f"{span / 60:g} min" if span >= 60 else f"{span:g} s"
    top = [
        f"{title}  mode {snap.mode or '-'}  used {snap.used} rejected {snap.rejected}",
        *header,
    ]
    temps = [
        f"{'signal':<{_NAME_W}s} {'value':>7s} {'unit':<4s} {'qualifier':<12s} {'sigma':5s} "
        f"last {span_text}",
        *(_temp_line(row, width) for row in snap.temps),
    ]
    if snap.faults is None:
        faults = ["faults  -"]
    else:
        faults = ["faults  " + (", ".join(snap.faults) if snap.faults else "none")]
    others = []
    for s in snap.signals:
        if s.name in ("ServiceMode", "FaultFlags"):
            continue
        text = f" ({s.text})" if s.text else ""
        others.append(f"  {s.name:<{_NAME_W - 2}s} {_num(s.value, '9.2f')} {s.unit}{text}")
    messages = []
    for m in snap.messages:
        expected = f"/{m.expected_hz:g}" if m.expected_hz else ""
        causes = " ".join(f"{k} {v}" for k, v in sorted(m.rejected.items())) or "0"
        state = "stale" if m.stale else "ok"
        e2e = "" if m.protected else " (no E2E)"
        messages.append(
            f"  {m.name:<18s} 0x{m.frame_id:03X} {m.rate_hz:5.1f}{expected} Hz {state:<5s} "
            f"used {m.used:<6d} rejected {causes}{e2e}"
        )
    # Sections in order of importance; the log fills what is left at the bottom.
    sections: list[list[str]] = [top, temps, faults]
    if others:
        sections.append(["other signals", *others])
    sections.append(["messages", *messages])
    lines: list[str] = []
    for section in sections:
        if len(lines) + len(section) > height:
            lines.extend(section[: max(0, height - len(lines))])
            break
        lines.extend(section)
    room = height - len(lines) - 1
    if log_lines and room > 0:
        lines.append("log")
        lines.extend(log_lines[-room:])
    cut = max(0, width - 1)
    return [line[:cut] for line in lines[:height]]


def plain_line(snap: Snapshot, prefix: str = "") -> str:
    """One line: ``t=... mode=... <temp>=<value><unit>[/<qualifier>][±<sigma>] ... faults=...``."""
    parts = [prefix] if prefix else []
    parts.append(f"mode={snap.mode or '-'}")
    for row in snap.temps:
        text = f"{row.name}={_num(row.value, '.1f').strip()}{row.unit}"
        if row.qualifier is not None:
            text += f"/{row.qualifier}"
        if row.sigma is not None:
            text += f"±{row.sigma:.1f}"
        parts.append(text)
    for s in snap.signals:
        if s.name in ("ServiceMode", "FaultFlags"):
            continue
        parts.append(f"{s.name}={_num(s.value, '.2f').strip()}{s.unit}")
    faults = "-" if snap.faults is None else (",".join(snap.faults) or "none")
    parts.append(f"faults={faults}")
    parts.append(f"used={snap.used} rejected={snap.rejected}")
    return " ".join(parts)
