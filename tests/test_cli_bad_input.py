"""Every entry point answers bad input with exit code 2 and a message naming the file, never a traceback.

Each `synthgen` and `python -m train` command is run in process (an exception escaping `main`
would fail the test, so "no traceback" is checked by construction) on the bad inputs it
takes: a missing folder or run, a scene file that is not YAML, a mesh that is random bytes,
a checkpoint cut short. The domain tests go deeper (tests/test_scene_errors.py,
test_background_inputs.py, test_mesh_inputs.py, test_hostile_shards.py, test_weight_files.py);
this table makes sure no command is left out.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from synthgen.cli import build_parser
from synthgen.cli import main as synthgen_main
from train.__main__ import main as train_main


@pytest.fixture()
def bad(tmp_path) -> dict[str, Path]:
    """Bad inputs: a missing path, a binary scene file, a mesh of random bytes, a truncated checkpoint run."""
    scene = tmp_path / "scene.yaml"
    scene.write_bytes(bytes(range(256)) * 4)
    mesh = tmp_path / "scan.ply"
    mesh.write_bytes(b"\x00\x13garbage" * 64)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "run.json").write_text('{"method": "ppn"')  # cut short
    (run / "checkpoints" / "best.pt").write_bytes(b"PK\x03\x04" + bytes(100))
    image = tmp_path / "photo.jpg"
    image.write_bytes(b"\xff\xd8\xff" + bytes(20))
    return {"missing": tmp_path / "nowhere", "scene": scene, "mesh": mesh, "run": run, "image": image,
            "out": tmp_path / "out"}  # fmt: skip


SYNTHGEN = [
    ("render", lambda b: ["render", str(b["scene"]), "--out", str(b["out"])], "scene"),
    ("render missing scene", lambda b: ["render", str(b["missing"]), "--out", str(b["out"])], "missing"),
    ("poses", lambda b: ["poses", str(b["scene"]), "--out", str(b["out"] / "p.png")], "scene"),
    ("render-preview", lambda b: ["render-preview", str(b["scene"]), "--out", str(b["out"] / "p.png")], "scene"),
    ("check", lambda b: ["check", str(b["missing"])], "missing"),
    ("preview", lambda b: ["preview", str(b["missing"]), "--out", str(b["out"] / "p.png")], "missing"),
    ("stats", lambda b: ["stats", str(b["missing"]), "--out", str(b["out"] / "s.png")], "missing"),
    ("export-bop", lambda b: ["export-bop", str(b["missing"]), "--out", str(b["out"])], "missing"),
    ("export-coco", lambda b: ["export-coco", str(b["missing"]), "--out", str(b["out"] / "c.json")], "missing"),
    (
        "import-bop",
        lambda b: ["import-bop", str(b["missing"]), "--models", str(b["missing"]), "--out", str(b["out"])],
        "missing",
    ),
    (
        "assets import",
        lambda b: ["assets", "import", str(b["mesh"]), "--name", "scan", "--into", str(b["out"])],
        "mesh",
    ),
    ("assets show", lambda b: ["assets", "show", "no_such_class", "--out", str(b["out"] / "a.png")], None),
]
TRAIN = [
    ("ppn", lambda b: ["ppn", "--data", str(b["missing"]), "--out", str(b["out"]), "--no-progress"], "missing"),
    ("marn", lambda b: ["marn", "--data", str(b["missing"]), "--out", str(b["out"]), "--no-progress"], "missing"),
    ("e2e", lambda b: ["e2e", "--data", str(b["missing"]), "--out", str(b["out"]), "--no-progress"], "missing"),
    ("ppn online", lambda b: ["ppn", "--online", str(b["scene"]), "--out", str(b["out"]), "--no-progress"], "scene"),
    ("eval", lambda b: ["eval", "--run", str(b["run"]), "--data", str(b["missing"]), "--no-progress"], "run"),
    ("eval missing run", lambda b: ["eval", "--run", str(b["missing"]), "--data", str(b["missing"])], "missing"),
    (
        "predict",
        lambda b: [
            "predict",
            str(b["image"]),
            "--run",
            str(b["run"]),
            "--camera",
            str(b["missing"]),
            "--out",
            str(b["out"]),
        ],
        None,
    ),
    ("show", lambda b: ["show", "--run", str(b["run"]), "--data", str(b["missing"]), "--out", str(b["out"])], "run"),
]


def _assert_refused(code: int, err: str, named: Path | None) -> None:
    assert code == 2, f"exit {code}: {err}"
    assert "error" in err.lower()
    assert "Traceback" not in err
    if named is not None:
        assert str(named) in err, f"the message does not name {named}: {err}"


@pytest.mark.parametrize("name, argv, named", SYNTHGEN, ids=[c[0] for c in SYNTHGEN])
def test_synthgen_commands_refuse_bad_input_with_exit_2_naming_it(bad, capsys, name, argv, named):
    code = synthgen_main(argv(bad))
    _assert_refused(code, capsys.readouterr().err, bad[named] if named else None)
    assert not bad["out"].exists() or name.startswith("render"), "nothing is written for bad input"


@pytest.mark.parametrize("name, argv, named", TRAIN, ids=[c[0] for c in TRAIN])
def test_train_commands_refuse_bad_input_with_exit_2_naming_it(bad, capsys, name, argv, named):
    code = train_main(argv(bad))
    _assert_refused(code, capsys.readouterr().err, bad[named] if named else None)


def test_the_table_covers_every_synthgen_command():
    commands = set(build_parser()._subparsers._group_actions[0].choices)
    covered = {c[0].split()[0] for c in SYNTHGEN}
    assert commands <= covered, f"commands without a bad-input case: {sorted(commands - covered)}"
