"""Progress bars (darswin_jax._progress, on rich.progress): what a log file and a terminal get."""

import io
import re

from rich.console import Console

from darswin_jax._progress import Progress


def _bar(total, *, terminal=False, **kwargs):
    buf = io.StringIO()
    console = Console(file=buf, width=100, force_terminal=terminal, color_system=None if not terminal else "standard")
    return Progress(total, console=console, **kwargs), buf


def test_a_log_file_gets_plain_lines_with_count_rate_eta_and_postfix():
    bar, buf = _bar(8, desc="train", unit="step", initial=2, plain_interval_s=0.0)
    for step in range(3, 9):
        bar.update(1, loss=0.3125, lr="1.00e-02")
        if step == 5:
            bar.set_postfix(val_d1=0.441)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 6  # one per update (interval 0), the final state not repeated by close()
    assert all("\x1b" not in line and "\r" not in line for line in lines)  # plain text
    first, last = lines[0], lines[-1]
    assert first.startswith("train") and " 3/8 " in first and "loss=0.3125 lr=1.00e-02" in first
    assert "val_d1" not in first and "val_d1=0.441" in lines[3]
    assert "100%" in last and " 8/8 " in last
    # elapsed < remaining, then the rate in the bar's unit.
    assert re.search(r"\d+:\d\d:\d\d < (\d+:\d\d:\d\d|-:--:--) (\S+|\?) step/s", last), last
    assert bar.count == 8


def test_plain_lines_are_rate_limited_and_close_prints_the_final_state():
    bar, buf = _bar(100, desc="generating", unit="pano", plain_interval_s=3600.0)
    for _ in range(100):
        bar.update(1)
    assert buf.getvalue() == ""  # nothing within the interval
    bar.close()
    bar.close()  # idempotent
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("generating") and "100/100" in lines[0] and "pano/s" in lines[0]


def test_a_terminal_gets_a_live_bar():
    bar, buf = _bar(10, terminal=True, desc="evaluate", unit="ξ")
    for _ in range(10):
        bar.update(1, delta1=0.5)
    bar.close()
    out = buf.getvalue()
    assert "━" in out and "10/10" in out and "delta1=0.5" in out and "ξ/s" in out


def test_disabled_prints_nothing():
    for terminal in (False, True):
        bar, buf = _bar(5, terminal=terminal, disable=True, plain_interval_s=0.0)
        bar.update(5, loss=1.0)
        bar.close()
        assert buf.getvalue() == ""


def test_unknown_total():
    bar, buf = _bar(None, desc="checking", unit="pano", plain_interval_s=0.0)
    bar.update(3)
    bar.close()
    assert buf.getvalue().splitlines()[-1].startswith("checking") and "3/?" in buf.getvalue()
