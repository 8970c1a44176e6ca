"""bench/report.py: a benchmark's section is replaced in place, and the next heading keeps its blank line;
the command it records is the `python -m bench.NAME` one that ran it."""

from __future__ import annotations

from pathlib import Path

from bench.report import bench_command, update_section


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


def test_machine_description_names_the_cpu_model_architecture_and_cores():
    import os
    import platform

    from bench.report import machine_description

    text = machine_description()
    assert text.endswith(f"{os.cpu_count()} cores") and platform.machine() in text
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        models = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                  if line.startswith("model name")]  # fmt: skip
        assert not models or text.startswith(models[0])


def test_the_recorded_command_is_the_module_invocation_not_the_file_path(monkeypatch):
    monkeypatch.setattr("sys.executable", "/venv/bin/python")
    monkeypatch.setattr("sys.argv", ["/repo/bench/render.py", "--images", "6"])  # what `python -m` sets
    assert bench_command("bench.render") == "python -m bench.render --images 6"
