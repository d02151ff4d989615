"""Progress bars on stderr: shown on a terminal only, and without a rate until it means something."""

from __future__ import annotations

import time

from tqdm import tqdm

RATE_AFTER_S = 1.0
"""No rate (nor time left) is shown before this many seconds of the bar..."""
RATE_AFTER_ITEMS = 3
"""...or before this many items counted since it started (a resumed count is not speed)."""

_WITHOUT_RATE = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"


def rate_is_meaningful(items: float, seconds: float) -> bool:
    return items >= RATE_AFTER_ITEMS and seconds >= RATE_AFTER_S


class ProgressBar(tqdm):
    """tqdm on stderr (with ``terminal_only``, off when stderr is not a terminal); its rate is
    the average since ``started`` (a ``time.perf_counter()`` reading, default: now) over the
    items counted since ``initial``, and shown only once ``rate_is_meaningful``."""

    def __init__(self, *args, started: float | None = None, terminal_only: bool = False, **kw):
        kw.setdefault("disable", None if terminal_only else False)  # None: off unless a terminal
        kw.setdefault("dynamic_ncols", True)
        super().__init__(*args, smoothing=0, **kw)
        if started is not None and hasattr(self, "start_t"):
            self.start_t -= time.perf_counter() - started

    @property
    def format_dict(self):
        d = super().format_dict  # without "initial" when disabled from the start
        if "initial" in d and not rate_is_meaningful(d["n"] - d["initial"], d["elapsed"]):
            d = {**d, "bar_format": _WITHOUT_RATE, "rate": None}
        return d
