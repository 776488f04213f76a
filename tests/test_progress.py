"""The training progress: a tqdm bar on a terminal; plain lines every few seconds, never a
redraw per log line, anywhere else (a pipe, a file).  `wolfpack up` through a pipe is
checked in test_viewer.py (`make demo`'s command)."""

from __future__ import annotations

import io

from deploy.progress import PLAIN_EVERY, TrainingProgress


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_progress_is_a_plain_line_every_few_seconds(capsys):
    err, clock = io.StringIO(), Clock()
    bar = TrainingProgress(10, "demo", file=err, clock=clock)
    assert bar.plain
    for ep in range(10):
        clock.now += 1.5  # an episode every 1.5 s
        bar.write(f"[world] log line {ep}")
        bar.episode(12, (3.0, 4.0), ep % 2 == 0)
    bar.close()
    lines = err.getvalue().splitlines()
    # at 6 s and 12 s, and where it ended: 15 s of training, PLAIN_EVERY = 5 s
    assert PLAIN_EVERY == 5.0
    assert [ln.split(" ep ")[0] for ln in lines] == ["demo: 4/10", "demo: 8/10", "demo: 10/10"]
    assert lines[-1].startswith("demo: 10/10 ep (100%), ret 7, steps 12, success 50%, ")
    assert "\r" not in err.getvalue()
    out = capsys.readouterr().out.splitlines()  # the log lines, as they are
    assert out == [f"[world] log line {ep}" for ep in range(10)]


def test_on_a_terminal_progress_is_a_bar_with_the_log_above_it(capsys):
    tty = Terminal()
    bar = TrainingProgress(3, "demo", file=tty)
    assert not bar.plain
    bar.write("[world] a log line")
    bar.episode(12, (3.0, 4.0), True)
    bar.close()
    assert "\r" in tty.getvalue() and "demo" in tty.getvalue()
    assert "3/3" not in tty.getvalue() and "1/3" in tty.getvalue()
    assert capsys.readouterr().out == "[world] a log line\n"
