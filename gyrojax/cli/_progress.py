"""Progress on stderr: elapsed-time stage lines, a percentage for one long step, a bar over
files, and notes (printed with --quiet too: that silences progress, not findings)."""

import sys
import time


class _Progress:
    """Stage-by-stage progress on stderr, with elapsed time."""

    def __init__(self, quiet: bool = False):
        self.start = time.perf_counter()
        self.quiet = quiet

    def __call__(self, message: str):
        if not self.quiet:
            print(f"[{time.perf_counter() - self.start:7.1f} s] {message}", file=sys.stderr,
                  flush=True)


class _Percent:
    """The fraction done of one long step, on stderr: redrawn in place on a terminal, every
    10% otherwise (a log file gets ten lines, not thousands)."""

    def __init__(self, label: str, quiet: bool = False):
        self.label, self.quiet, self.shown = label, quiet, -1
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def __call__(self, fraction: float):
        pct = int(100 * fraction)
        if self.quiet or pct == self.shown or (not self.tty and pct // 10 == self.shown // 10):
            return
        self.shown = pct
        line = f"  {self.label}: {pct:3d}% ({time.perf_counter() - self.start:.0f} s)"
        end = "\n" if (not self.tty or pct == 100) else ""
        print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


class _Bar:
    """A progress bar over a known number of steps, on stderr ('\\r'-redrawn on a terminal)."""

    def __init__(self, total: int, quiet: bool = False, width: int = 30):
        self.total, self.done, self.quiet, self.width = max(total, 1), 0, quiet, width
        self.start = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def step(self, message: str, steps: int = 1):
        self.done += steps
        if self.quiet:
            return
        filled = int(self.width * self.done / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        line = (f"[{bar}] {self.done}/{self.total} {time.perf_counter() - self.start:6.1f} s "
                f"{message}")
        end = "\n" if (not self.tty or self.done == self.total) else ""
        print(("\r" if self.tty else "") + line[:160], end=end, file=sys.stderr, flush=True)


def _note(args, message, kind: str | None = "note") -> None:
    """A note on stderr: printed with --quiet too (that silences progress, not findings);
    not by a `_batch_units` probe, whose notes come once, after it. Where `args._notes` is a
    list (a file's task on a Dask worker) the line goes there, to be printed by the command."""
    if getattr(args, "_probe", False):
        return
    line = f"gyrojax: {kind}: {message}" if kind else f"gyrojax: {message}"
    if getattr(args, "_notes", None) is not None:
        args._notes.append(line)
    else:
        print(line, file=sys.stderr)
