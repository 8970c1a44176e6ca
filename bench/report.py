"""Writing benchmark results into BENCHMARKS.md: one section per benchmark, replaced in place."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from synthgen.core.files import write_text_atomic

__all__ = ["machine_description", "update_section"]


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
