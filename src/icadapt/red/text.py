"""RED as text: ``95% [69%, 113%], grid 75%–125%``, ``≥`` on an end that is only a lower bound."""

from __future__ import annotations

import math

from icadapt.red.curve import Interval, REDResult, SideRED


def _pct(x: float) -> str:
    return "∞" if math.isinf(x) else f"{100 * x:.0f}%"


def format_interval(value: float, lower_bound: bool, interval: Interval | None) -> str:
    """``95% [69%, 113%]``: a RED and its interval, ``≥`` on an end that is only a lower bound."""
    text = f"{'≥' if lower_bound else ''}{_pct(value)}"
    if interval is not None:
        text += f" [{_pct(interval.low)}, {'≥' if interval.open_high else ''}{_pct(interval.high)}]"
    return text


def _format_bracket(bracket: tuple[float, float] | None) -> str:
    if bracket is None:
        return ""
    lo, hi = bracket
    return f", grid {_pct(lo)}" if lo == hi else f", grid {_pct(lo)}–{_pct(hi)}"


def format_side(side: SideRED, interval: Interval | None = None) -> str:
    """``80% [40%, 111%], grid 50%–100%``: one side's RED, its interval, and its grid bracket."""
    return format_interval(side.red, side.lower_bound, interval) + _format_bracket(side.red_bracket)


def format_mean(res: REDResult) -> str:
    """``95% [69%, 113%], grid 75%–125%``: the mean of both sides, its interval, and its grid bracket."""
    boot = res.bootstrap.mean if res.bootstrap is not None else None
    return format_interval(res.mean, res.lower_bound, boot) + _format_bracket(res.red_bracket)


def format_red(res: REDResult) -> str:
    """`format_mean` and then each side's value: ``95% [69%, 113%], grid 75%–125% (− 80% / + 110%)``."""
    return (f"{format_mean(res)} (− {format_interval(res.negative.red, res.negative.lower_bound, None)}"
            f" / + {format_interval(res.positive.red, res.positive.lower_bound, None)})")
