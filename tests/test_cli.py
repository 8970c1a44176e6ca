from __future__ import annotations

import argparse
import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh
import yaml
from PIL import Image

import synthgen.cli
from synthgen.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "synthgen.cli", *args], capture_output=True, text=True, timeout=300)


def test_assets_list_prints_the_thirteen_classes(capsys):
    assert main(["assets", "list"]) == 0
    out = capsys.readouterr().out
    assert "13 classes" in out
    for name in ("die", "giraffe_parent", "rhino_child"):
        assert f" {name} " in out


def test_assets_show_writes_a_turntable_sheet(tmp_path):
    out = tmp_path / "die.png"
    assert main(["assets", "show", "die", "--out", str(out), "--views", "4"]) == 0
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape[1] == 6 * 220  # 4 turntable views plus top and bottom for the die
    assert image.std() > 20  # not a blank sheet
    wood = (image[..., 0] > 150) & (image[..., 0] > image[..., 2] + 40)
    assert wood.mean() > 0.05


def test_imported_mesh_becomes_a_class_listed_and_usable(tmp_path):
    box = trimesh.creation.box((40.0, 30.0, 20.0))  # millimetres
    src = tmp_path / "block.obj"
    box.export(src)
    into = tmp_path / "mine"
    result = run_cli("assets", "import", str(src), "--name", "block", "--units", "mm", "--into", str(into))
    assert result.returncode == 0, result.stderr
    meta = yaml.safe_load((into / "block.yaml").read_text())
    assert abs(meta["diameter"] - np.sqrt(0.04**2 + 0.03**2 + 0.02**2)) < 1e-6
    listed = run_cli("assets", "list", "--asset-dir", str(into))
    assert "block" in listed.stdout and "14 classes" in listed.stdout
    scene = tmp_path / "scene.yaml"
    scene.write_text(
        yaml.safe_dump(
            {
                "camera": {"width": 160, "height": 120, "K": [200.0, 200.0, 79.5, 59.5]},
                "objects": {"classes": ["block", "die"], "count": [2, 2], "asset_dirs": [str(into)]},
                "pose": {"z": [0.3, 0.5]},
            }
        )
    )
    drawn = run_cli("poses", str(scene), "--out", str(tmp_path / "poses.png"), "--n", "2")
    assert drawn.returncode == 0, drawn.stderr
    assert (tmp_path / "poses.png").stat().st_size > 1000


def test_wrong_units_give_a_one_line_error_with_the_fix(tmp_path):
    src = tmp_path / "big.obj"
    trimesh.creation.box((40.0, 30.0, 20.0)).export(src)
    result = run_cli("assets", "import", str(src), "--name", "big", "--into", str(tmp_path / "x"))
    assert result.returncode == 2
    assert "did you mean --units mm" in result.stderr
    assert "Traceback" not in result.stderr


def test_bad_scene_gives_a_one_line_error_naming_the_field(tmp_path):
    scene = tmp_path / "bad.yaml"
    scene.write_text("camera: {preset: kinect_v2_color_crop}\nobjects: {classes: [die]}\npose: {z: [0.9, 0.3]}\n")
    result = run_cli("poses", str(scene), "--out", str(tmp_path / "p.png"))
    assert result.returncode == 2
    assert f"{scene}: pose.z: [0.9, 0.3]: min 0.9 > max 0.3" in result.stderr
    assert "Traceback" not in result.stderr


def _subcommands(parser: argparse.ArgumentParser) -> list[str]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(actions) == 1
    return list(actions[0].choices)


def test_docstring_first_line_names_every_subcommand():
    first_line = synthgen.cli.__doc__.splitlines()[0]
    words = {w.strip(".,:`") for w in first_line.split()}
    commands = _subcommands(build_parser())
    assert len(commands) >= 9
    missing = [c for c in commands if c not in words]
    assert not missing, f"synthgen/cli.py docstring first line does not name {missing}"
    assert build_parser().description == first_line


def test_the_demo_is_not_a_synthgen_command_but_train_demo():
    assert "demo" not in _subcommands(build_parser())
    assert not (REPO / "synthgen" / "demo.py").exists()
    result = subprocess.run(
        [sys.executable, "-m", "train.demo", "--help"], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert result.returncode == 0, result.stderr
    assert "--out" in result.stdout and "--train-minutes" in result.stdout


def test_synthgen_never_imports_train():
    offenders = []
    for path in sorted((REPO / "synthgen").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(REPO)}: import {n}" for n in names if n.split(".")[0] == "train"]
    assert not offenders


def test_bad_override_gives_a_one_line_error_naming_the_field(tmp_path, capsys):
    scene = REPO / "scenes" / "smoke.yaml"
    assert main(["render", str(scene), "--out", str(tmp_path / "d"), "--images", "0"]) == 2
    err = capsys.readouterr().err
    assert f"{scene}: output.images override: 0 (expected a positive integer)" in err
    assert not (tmp_path / "d").exists()
