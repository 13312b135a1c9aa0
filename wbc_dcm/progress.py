"""Progress bars through ``tqdm``: simulated time of one run, finished runs of a sweep.

Both come from ``tqdm.auto``, so a Jupyter kernel gets the widget form (with ``ipywidgets``
installed) and a terminal the text bar on stderr. A bar is shown only when asked for and when
someone can see it: in a notebook, or when stderr is a terminal (a log file or a pipe gets no
carriage-return noise). A disabled bar costs one attribute test per call.

>>> from wbc_dcm.progress import Progress
>>> bar = Progress(total=23.8, enabled=True)      # seconds of simulated time
>>> bar.update(1.0, "steps 1")                    # t (s), and a short status after the bar
>>> bar.close()

``Progress`` has the interface of the runner's former bar (``enabled``, ``update(t, extra)``,
``close()``) so :func:`wbc_dcm.sim.simulate` can use it as it is.
"""

from __future__ import annotations

import sys

# Simulated seconds between two calls into tqdm: the loop ticks at 200 Hz; one call every 0.1 s of
# simulated time (tqdm itself redraws at most 10 times a wall second) keeps the bar's cost per
# tick to one comparison.
UPDATE_PERIOD = 0.1


def in_notebook() -> bool:
    """True inside a Jupyter kernel whose front end can show tqdm's widget form."""
    import tqdm.auto
    import tqdm.notebook

    return issubclass(tqdm.auto.tqdm, tqdm.notebook.tqdm)  # (tqdm.auto picks the notebook form in a kernel)


def visible(enabled: bool = True) -> bool:
    """Whether a bar asked for (``enabled``) can be seen: in a notebook or on a terminal's stderr."""
    return bool(enabled) and (in_notebook() or sys.stderr.isatty())


def bar(total: float, desc: str = "", unit: str = "it", enabled: bool = True, **kw):
    """A ``tqdm.auto`` bar, disabled (a no-op) when it cannot be seen (see :func:`visible`)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not visible(enabled), dynamic_ncols=True, **kw)


class Progress:
    """Simulated time of a run as a bar: ``update(t, extra)`` with ``t`` in seconds, ``close()``."""

    def __init__(self, total: float, enabled: bool = True, desc: str = "sim"):
        self.total = float(total)
        self.enabled = visible(enabled)
        self._last = -float("inf")
        self._t, self._extra = 0.0, ""
        self._bar = bar(round(self.total, 2), desc=desc, unit="s", enabled=self.enabled,
                        bar_format="{desc} {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}]{postfix}")

    def update(self, t: float, extra: str = "") -> None:
        """Move the bar to simulated time ``t`` (s); ``extra`` is shown after it (e.g. ``"steps 4"``)."""
        if not self.enabled:
            return
        self._t, self._extra = t, extra
        if t - self._last < UPDATE_PERIOD:
            return
        self._last = t
        self._move()

    def _move(self) -> None:
        if self._extra:
            self._bar.set_postfix_str(self._extra, refresh=False)
        self._bar.update(round(min(self._t, self.total), 2) - self._bar.n)  # redrawn at most 10 times a second

    def close(self) -> None:
        """End the bar at the last time given (idempotent)."""
        if self.enabled and self._t > self._last:
            self._move()
        self._bar.close()
        self.enabled = False
