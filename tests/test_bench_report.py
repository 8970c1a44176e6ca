"""bench/report.py: a benchmark's section is replaced in place, and the next heading keeps its blank line."""

from __future__ import annotations

from bench.report import update_section


def test_a_section_is_replaced_in_place_with_a_blank_line_before_the_next(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text("# Benchmarks\n\n## A\n\nold a\n\nmore\n\n## B\n\nb\n")
    update_section(path, "## A", "## A\n\nnew a\n")
    assert path.read_text() == "# Benchmarks\n\n## A\n\nnew a\n\n## B\n\nb\n"
    update_section(path, "## B", "## B\n\nnew b\n")
    assert path.read_text() == "# Benchmarks\n\n## A\n\nnew a\n\n## B\n\nnew b\n"


def test_a_missing_section_is_appended(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    update_section(path, "## C", "## C\n\nc\n")
    assert path.read_text() == "# Benchmarks\n\n## C\n\nc\n"
