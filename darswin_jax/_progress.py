"""A dependency-free progress bar for long work (training, data generation, evaluation).

Writes one self-overwriting line to stderr when it is a terminal, and a plain line every few seconds otherwise
(log files, CI), so long jobs always show that they are alive, how fast they go and when they will end.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO, TypeVar

T = TypeVar("T")


def _format_seconds(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):  # NaN or unknown
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


class Progress:
    """Progress of `total` units of work (None when unknown).

    `update(n, **postfix)` advances by `n` and shows the postfix values (e.g. loss=0.31, lr=0.01).
    """

    def __init__(
        self,
        total: int | None,
        desc: str = "",
        unit: str = "it",
        *,
        stream: TextIO | None = None,
        min_interval_s: float = 0.2,
        plain_interval_s: float = 5.0,
        initial: int = 0,
        disable: bool = False,
    ):
        self.total = total
        self.desc = desc
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.count = initial
        self._start_count = initial
        self._start = time.perf_counter()
        self._last_print = 0.0
        self._postfix: dict[str, Any] = {}
        self._disable = disable
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._interval = min_interval_s if self._tty else plain_interval_s
        self._closed = False

    @property
    def rate(self) -> float:
        elapsed = time.perf_counter() - self._start
        done = self.count - self._start_count
        return done / elapsed if elapsed > 0 and done > 0 else 0.0

    def update(self, n: int = 1, **postfix: Any) -> None:
        self.count += n
        if postfix:
            self._postfix.update(postfix)
        now = time.perf_counter()
        finished = self.total is not None and self.count >= self.total
        if now - self._last_print >= self._interval or finished:
            self._last_print = now
            self._render()

    def set_postfix(self, **postfix: Any) -> None:
        self._postfix.update(postfix)

    def line(self) -> str:
        elapsed = time.perf_counter() - self._start
        rate = self.rate
        parts = [self.desc] if self.desc else []
        if self.total:
            frac = min(self.count / self.total, 1.0)
            width = 20
            filled = int(frac * width)
            parts.append(
                f"{100 * frac:3.0f}%|{'#' * filled}{'.' * (width - filled)}| {self.count}/{self.total}"
            )
            eta = (self.total - self.count) / rate if rate > 0 else float("nan")
            timing = f"[{_format_seconds(elapsed)}<{_format_seconds(eta)}, {rate:.3g} {self.unit}/s]"
        else:
            parts.append(f"{self.count} {self.unit}")
            timing = f"[{_format_seconds(elapsed)}, {rate:.3g} {self.unit}/s]"
        parts.append(timing)
        if self._postfix:
            parts.append(" ".join(f"{k}={_format_value(v)}" for k, v in self._postfix.items()))
        return " ".join(parts)

    def _render(self) -> None:
        if self._disable:
            return
        text = self.line()
        if self._tty:
            self.stream.write("\r" + text + "\x1b[K")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self._disable:
            self._render()
            if self._tty:
                self.stream.write("\n")
                self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress(iterable: Iterable[T], total: int | None = None, desc: str = "", **kwargs: Any) -> Iterator[T]:
    """Iterate over `iterable`, showing a progress bar."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with Progress(total, desc, **kwargs) as bar:
        for item in iterable:
            yield item
            bar.update()
