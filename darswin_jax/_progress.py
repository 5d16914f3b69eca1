"""The package's progress bars (training, data generation, evaluation): `rich.progress`, configured once.

On a terminal rich draws a live bar on stderr. Elsewhere (log files, CI) rich would print only the final state, so
the bar prints its line every few seconds instead, and once at the end: long jobs always show that they are alive,
how fast they go and when they will end.
"""

from __future__ import annotations

import time
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    ProgressColumn,
    Task,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.progress import Progress as _RichProgress
from rich.text import Text

__all__ = ["Progress"]


class _RateColumn(ProgressColumn):
    """Units per second (rich's own speed column counts bytes)."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:.3g} {task.fields['unit']}/s" if speed else f"? {task.fields['unit']}/s")


class _PostfixColumn(ProgressColumn):
    """The latest postfix values, e.g. loss=0.31 lr=1.00e-02."""

    def render(self, task: Task) -> Text:
        values = task.fields["postfix"]
        return Text(" ".join(f"{k}={f'{v:.4g}' if isinstance(v, float) else v}" for k, v in values.items()))


class _TimeColumn(ProgressColumn):
    """Elapsed time, and "< the estimated time left" when the total is known (rich's own two columns)."""

    def __init__(self):
        super().__init__()
        self._elapsed, self._remaining = TimeElapsedColumn(), TimeRemainingColumn()

    def render(self, task: Task) -> Text:
        elapsed = self._elapsed.render(task)
        if task.total is None:
            return elapsed
        return Text.assemble(elapsed, " < ", self._remaining.render(task))


def _columns(with_bar: bool) -> list[ProgressColumn]:
    bar = [BarColumn(bar_width=20)] if with_bar else []
    return [
        TextColumn("{task.description}"),
        TaskProgressColumn(),
        *bar,
        MofNCompleteColumn(),
        _TimeColumn(),
        _RateColumn(),
        _PostfixColumn(),
    ]


class Progress:
    """Progress of `total` units of work (None when unknown), shown on stderr unless `disable`.

    `update(n, **postfix)` advances by `n` and shows the postfix values; `set_postfix(**postfix)` only sets them.
    `initial` units count as done already (a resumed run) without entering the rate or the ETA.
    """

    def __init__(
        self,
        total: int | None,
        desc: str = "",
        unit: str = "it",
        *,
        initial: int = 0,
        disable: bool = False,
        console: Console | None = None,
        plain_interval_s: float = 5.0,
    ):
        self._console = console if console is not None else Console(stderr=True)
        self._live = self._console.is_terminal and not self._console.is_dumb_terminal
        self._rich = _RichProgress(*_columns(self._live), console=self._console, disable=disable)
        self._task = self._rich.add_task(desc, total=total, completed=initial, unit=unit, postfix={})
        self._disable = disable
        self._interval = plain_interval_s
        self._last_line = time.perf_counter()
        self._printed: tuple[float, dict[str, Any]] | None = None
        self._closed = False
        if self._live and not disable:
            self._rich.start()

    @property
    def count(self) -> int:
        return int(self._rich.tasks[0].completed)

    def update(self, n: int = 1, **postfix: Any) -> None:
        if postfix:
            self.set_postfix(**postfix)
        self._rich.update(self._task, advance=n)
        if not self._live and not self._disable and time.perf_counter() - self._last_line >= self._interval:
            self._print_line()

    def set_postfix(self, **postfix: Any) -> None:
        task = self._rich.tasks[0]
        self._rich.update(self._task, postfix={**task.fields["postfix"], **postfix})

    def line(self) -> str:
        """The bar's current state as one line of plain text (what a non-terminal gets)."""
        task = self._rich.tasks[0]
        parts = [column(task) for column in _columns(with_bar=False)]
        return " ".join(p.plain for p in parts if isinstance(p, Text) and p.plain)

    def _state(self) -> tuple[float, dict[str, Any]]:
        task = self._rich.tasks[0]
        return task.completed, dict(task.fields["postfix"])

    def _print_line(self) -> None:
        self._last_line = time.perf_counter()
        self._printed = self._state()
        self._console.print(self.line(), soft_wrap=True, highlight=False, markup=False)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._live and not self._disable:
            self._rich.stop()
        elif not self._disable and self._printed != self._state():  # the final state, unless just printed
            self._print_line()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
