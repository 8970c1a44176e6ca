"""Writing benchmark results into BENCHMARKS.md: one section per benchmark, replaced in place."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

from synthgen.core.files import write_text_atomic

__all__ = ["bench_command", "machine_description", "update_section"]


def bench_command(module: str) -> str:
    """The command that ran this benchmark as a section records it, e.g. "python -m bench.render --images 6".

    Args:
        module: the benchmark's module name ("bench.render"); under `python -m`, sys.argv[0] is its
            absolute file path, which says nothing to a reader on another machine.
    """
    return " ".join([Path(sys.executable).name, "-m", module, *sys.argv[1:]])


def machine_description() -> str:
    """The CPU the benchmark ran on, e.g. "AMD EPYC (x86_64), 2 cores": runs on other CPUs differ
    by more than run-to-run noise, so a result names its CPU model (Linux: /proc/cpuinfo)."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    arch = platform.machine() or "unknown architecture"
    return f"{model} ({arch}), {os.cpu_count()} cores" if model else f"{arch}, {os.cpu_count()} cores"


def update_section(path: str | Path, heading: str, section: str) -> None:
    """Replace the section that starts with `heading` (or append it) in the markdown file (atomically)."""
    out = Path(path)
    text = out.read_text() if out.exists() else "# Benchmarks\n\n"
    start = text.find(heading)
    if start >= 0:
        end = text.find("\n## ", start + 1)
        rest = text[end + 1 :] if end >= 0 else ""
        # A blank line before the next heading, however the new section ends.
        text = text[:start] + (section.rstrip("\n") + "\n\n" if rest else section) + rest
    else:
        text = text.rstrip("\n") + "\n\n" + section
    write_text_atomic(out, text)
