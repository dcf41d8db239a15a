"""Progress bars that read well both on a terminal and in a log file.

On a terminal :func:`progress` is a tqdm bar. Anywhere else (stderr redirected to a file,
a pipe, CI) tqdm's carriage-return redraws turn into thousands of lines, so a plain
reporter prints a handful instead: one when the work starts, one each time another tenth
is done or another 30 seconds have passed, and one when it ends.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any, Generic, Protocol, TypeVar

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)

__all__ = ["LINE_INTERVAL_S", "ProgressBar", "progress"]

LINE_INTERVAL_S = 30.0
"""A plain reporter prints at least this often (seconds) while work is going on."""
_STEPS = 10
"""... and each time another 1 / _STEPS of the total is done."""


class ProgressBar(Protocol[T_co]):
    """What every progress object offers (a tqdm bar offers all of it too)."""

    def __iter__(self) -> Iterator[T_co]: ...

    def update(self, n: int = 1) -> Any: ...

    def set_postfix(self, **values: Any) -> Any: ...

    def close(self) -> None: ...


def progress(
    iterable: Iterable[T] | None = None,
    *,
    desc: str = "",
    unit: str = "it",
    total: int | None = None,
    initial: int = 0,
    enabled: bool = True,
    leave: bool = True,
    stream: IO[str] | None = None,
) -> ProgressBar[T]:
    """Progress over ``iterable`` (iterate the result) or over ``total`` units (call
    ``update(n)``), then ``close()``.

    Args:
        iterable: the items; ``total`` defaults to its ``len()`` when it has one.
        desc: what is being done, the start of every line.
        unit: what one step is ("frame", "step").
        total: number of steps, if known (without it the plain reporter prints by time only).
        initial: steps already done (a resumed run).
        enabled: False gives a silent object that only passes the items through.
        leave: keep a terminal bar on screen once it is closed (tqdm's ``leave``).
        stream: where to write (default: ``sys.stderr`` at call time). A terminal gets a
            tqdm bar, anything else the plain lines.
    """
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    if not enabled:
        return _Silent(iterable)
    out = sys.stderr if stream is None else stream
    if _is_terminal(out):
        from tqdm import tqdm

        return tqdm(
            iterable, desc=desc, unit=unit, total=total, initial=initial, leave=leave, file=out
        )
    return _Lines(iterable, desc, unit, total, initial, out)


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class _Silent(Generic[T]):
    """Progress switched off: the items pass through, the calls do nothing."""

    def __init__(self, iterable: Iterable[T] | None) -> None:
        self._iterable = iterable

    def __iter__(self) -> Iterator[T]:
        if self._iterable is None:
            raise TypeError("this progress object was made without an iterable")
        return iter(self._iterable)

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **values: Any) -> None:
        pass

    def close(self) -> None:
        pass


class _Lines(Generic[T]):
    """A few whole lines instead of a redrawn bar (start, each tenth or 30 s, end)."""

    def __init__(
        self,
        iterable: Iterable[T] | None,
        desc: str,
        unit: str,
        total: int | None,
        initial: int,
        stream: IO[str],
    ) -> None:
        self._iterable = iterable
        self._desc = desc
        self._unit = unit
        self._total = total
        self._n = initial
        self._stream = stream
        self._postfix = ""
        self._closed = False
        self._t0 = time.monotonic()
        self._last_line = self._t0
        self._next_step = self._step_of(initial) + 1
        start = f"{initial}/{total}" if total is not None else str(initial)
        self._write(f"start, {start} {unit}")

    def __iter__(self) -> Iterator[T]:
        if self._iterable is None:
            raise TypeError("this progress object was made without an iterable")
        try:
            for item in self._iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def update(self, n: int = 1) -> None:
        self._n += n
        now = time.monotonic()
        step = self._step_of(self._n)
        if step >= self._next_step and not self._finished():
            self._next_step = step + 1
            self._line(now)
        elif now - self._last_line >= LINE_INTERVAL_S and not self._finished():
            self._line(now)

    def set_postfix(self, **values: Any) -> None:
        self._postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        elapsed = time.monotonic() - self._t0
        done = f"{self._n}/{self._total}" if self._total is not None else str(self._n)
        # Closed early (an error, a break): say so rather than "done".
        word = "stopped at" if self._total is not None and self._n < self._total else "done,"
        self._write(f"{word} {done} {self._unit} in {elapsed:.1f} s" + self._extra())

    # ------------------------------------------------------------------------ internals
    def _step_of(self, n: int) -> int:
        if not self._total:
            return 0
        return min(_STEPS, n * _STEPS // self._total)

    def _finished(self) -> bool:
        return self._total is not None and self._n >= self._total

    def _line(self, now: float) -> None:
        self._last_line = now
        elapsed = now - self._t0
        if self._total:
            share = f"{self._n}/{self._total} {self._unit} ({100 * self._n / self._total:.0f}%)"
        else:
            share = f"{self._n} {self._unit}"
        self._write(f"{share}, {elapsed:.1f} s" + self._extra())

    def _extra(self) -> str:
        return f", {self._postfix}" if self._postfix else ""

    def _write(self, text: str) -> None:
        prefix = f"{self._desc}: " if self._desc else ""
        self._stream.write(prefix + text + "\n")
        self._stream.flush()
