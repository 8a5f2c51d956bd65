"""Shared by the benchmarks: appending a measured table to benchmarks/RESULTS.md."""

from pathlib import Path


def record(text: str) -> None:
    """Append `text` and a blank line to RESULTS.md, next to this file."""
    with open(Path(__file__).with_name("RESULTS.md"), "a") as f:
        f.write(text + "\n\n")
