"""The progress line of ``gaitlab tune``: trials done, failures, best so far, time left.

On a terminal the line is rewritten in place (``\\r``); otherwise (a log file, CI) each update
is a line of its own.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TextIO

from gaitlab.tune.objectives import Objective

if TYPE_CHECKING:
    from optuna.trial import FrozenTrial

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``42s``, ``3m05s``, ``2h10m``."""
    s = max(0, round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    """A callable for :func:`~gaitlab.tune.study.run_study`'s ``progress``.

    Args:
        objectives: the study's objectives (for the best value's text).
        stream: where the line goes (default stderr).
        clock: a monotonic clock [s].
    """

    def __init__(
        self,
        objectives: Sequence[Objective],
        *,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._objectives = tuple(objectives)
        self._stream = stream if stream is not None else sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._clock = clock
        self._start = clock()
        self._first_done: int | None = None
        self._width = 0

    def text(self, done: int, total: int, best: FrozenTrial | None, failed: int) -> str:
        if self._first_done is None:
            self._first_done = done - 1
        ran = done - self._first_done
        elapsed = self._clock() - self._start
        eta = format_duration(elapsed / ran * (total - done)) if ran > 0 else "?"
        if best is None:
            shown = "none yet"
        else:
            values = ", ".join(
                f"{o.name} {o.format(v)}"
                for o, v in zip(self._objectives, best.values, strict=True)
            )
            shown = f"{values} (trial {best.number})"
        return f"tune: {done}/{total} trials, {failed} failed, best {shown}, ETA {eta}"

    def __call__(self, done: int, total: int, best: Any, failed: int) -> None:
        line = self.text(done, total, best, failed)
        if self._tty:
            self._stream.write("\r" + line.ljust(self._width))
            self._width = max(self._width, len(line))
        else:
            self._stream.write(line + "\n")
        self._stream.flush()

    def close(self) -> None:
        """End the in-place line (terminal only)."""
        if self._tty and self._width:
            self._stream.write("\n")
            self._stream.flush()
            self._width = 0
