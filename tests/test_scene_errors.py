"""Bad scene files: one message naming the file, the field and the fix; exit 2 from the CLI.

Most cases go through `load_scene_config` on a file in tmp_path; a few go through the
CLI in a subprocess (each costs seconds of imports) to see exit status 2 and no
traceback. Infeasible scenes fail in `check_scene_feasible`, before any render.
"""

from __future__ import annotations

import copy
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from synthgen.scene.config import ConfigError, load_scene_config, parse_scene_config
from synthgen.scene.poses import check_scene_feasible

REPO = Path(__file__).resolve().parents[1]
SMOKE = yaml.safe_load((REPO / "scenes" / "smoke.yaml").read_text())


def with_field(path: str, value) -> dict:
    """smoke.yaml with the field at dotted `path` set to `value` (sections created as needed)."""
    data = copy.deepcopy(SMOKE)
    *sections, key = path.split(".")
    node = data
    for name in sections:
        node = node.setdefault(name, {})
    node[key] = value
    return data


def write_scene(tmp_path: Path, data, name: str = "bad_scene.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "synthgen.cli", *args], capture_output=True, text=True, timeout=300, cwd=REPO
    )


# (id, field path, bad value, field quoted in the message, words of the fix)
BAD_FIELDS = [
    ("z_zero", "pose.z", [0, 0.2], "pose.z", "> 0"),
    ("z_negative", "pose.z", [-0.5, 0.2], "pose.z", "> 0"),
    ("z_scalar_zero", "pose.z", 0, "pose.z", "> 0"),
    ("z_min_above_max", "pose.z", [0.9, 0.3], "pose.z", "min <= max"),
    ("z_word", "pose.z", "near", "pose.z", "or auto"),
    ("min_in_view_zero", "pose.min_in_view", 0, "pose.min_in_view", "(0.0, 1.0]"),
    ("min_in_view_above_one", "pose.min_in_view", 1.5, "pose.min_in_view", "[0.0, 1.0]"),
    ("min_in_view_nan", "pose.min_in_view", float("nan"), "pose.min_in_view", "[0.0, 1.0]"),
    ("min_in_view_string", "pose.min_in_view", "0.8", "pose.min_in_view", "a number"),
    ("images_zero", "output.images", 0, "output.images", "integer >= 1"),
    ("images_negative", "output.images", -5, "output.images", "integer >= 1"),
    ("images_bool", "output.images", True, "output.images", "integer >= 1"),
    ("images_float", "output.images", 2.5, "output.images", "integer >= 1"),
    ("images_string", "output.images", "ten", "output.images", "integer >= 1"),
    ("unknown_class", "objects.classes", ["dye"], "objects.classes", "a known class: die, "),
    ("empty_classes", "objects.classes", [], "objects.classes", "non-empty list"),
    ("classes_mapping", "objects.classes", {"die": 1}, "objects.classes", "non-empty list"),
    ("count_zero", "objects.count", [0, 2], "objects.count", "min <= max"),
    ("light_power_negative", "lighting.intensity_w", [-10, 60], "lighting.intensity_w", ">= 0.0"),
    ("light_power_string", "lighting.intensity_w", "bright", "lighting.intensity_w", "watts"),
    ("width_zero", "camera.width", 0, "camera.width", "integer in [16, 8192]"),
    ("height_zero", "camera.height", 0, "camera.height", "integer in [16, 8192]"),
    ("width_bool", "camera.width", True, "camera.width", "integer in [16, 8192]"),
    ("K_strings", "camera.K", ["a", "b", "c", "d"], "camera.K", "fx, fy > 0"),
    ("pose_list", "pose", [1, 2], "pose", "a mapping of fields"),
    ("lighting_string", "lighting", "bright", "lighting", "a mapping of fields"),
    ("splits_nan", "output.splits", {"train": float("nan")}, "output.splits", "summing to 1"),
    ("splits_sum", "output.splits", {"train": 0.5, "val": 0.2}, "output.splits", "summing to 1"),
    ("depth_int", "output.depth", 1, "output.depth", "true or false"),
    ("renderer_unknown", "render.renderer", "povray", "render.renderer", "one of blender, mitsuba"),
    ("asset_dir_missing", "objects.asset_dirs", ["no_such_folder"], "objects.asset_dirs", "no such folder"),
    ("asset_dirs_string", "objects.asset_dirs", "assets_user", "objects.asset_dirs", "a list of folder"),
    ("background_missing", "background.source", "no_such_folder", "background.source", "existing folder"),
    ("unknown_key", "pose.colision", "mesh", "pose.colision", "unknown key (expected one of:"),
    ("highlight_below_target", "exposure.highlight_level", 100, "exposure.highlight_level", ">= target"),
]


@pytest.mark.parametrize(
    ("field", "value", "quoted", "fix"), [c[1:] for c in BAD_FIELDS], ids=[c[0] for c in BAD_FIELDS]
)
def test_bad_field_names_the_file_the_field_and_the_fix(tmp_path, field, value, quoted, fix):
    path = write_scene(tmp_path, with_field(field, value))
    with pytest.raises(ConfigError) as err:
        load_scene_config(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {quoted}: "), message
    assert "expected" in message and fix in message, message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("text", "quoted"),
    [
        ("camera: [160, 120\n", "not valid YAML"),
        ("- just\n- a list\n", "top level: "),
        ("42\n", "top level: "),
        ("camera: !!python/object/apply:os.system [ls]\n", "not valid YAML"),
    ],
    ids=["syntax_error", "list_document", "scalar_document", "python_tag"],
)
def test_a_file_that_is_not_a_scene_mapping_is_refused_with_its_name(tmp_path, text, quoted):
    path = write_scene(tmp_path, text)
    with pytest.raises(ConfigError, match=rf"^{path}: {quoted}"):
        load_scene_config(path)


def test_a_binary_file_is_refused_as_not_text(tmp_path):
    path = tmp_path / "binary.yaml"
    path.write_bytes(b"\xff\xfe\x00camera")
    with pytest.raises(ConfigError, match=rf"^{path}: cannot be read as UTF-8 text"):
        load_scene_config(path)


def test_a_bad_value_is_quoted_short_however_large(tmp_path):
    path = write_scene(tmp_path, with_field("objects.classes", ["x" * 5000]))
    with pytest.raises(ConfigError) as err:
        load_scene_config(path)
    assert "objects.classes" in str(err.value) and len(str(err.value)) < 1000


# ----------------------------------------------------------------------------- infeasible


def test_depths_too_far_to_cover_a_pixel_fail_with_the_feasible_z_range(registry):
    config = parse_scene_config(with_field("pose.z", [5.0, 6.0]), "scenes/far.yaml")
    with pytest.raises(ConfigError) as err:
        check_scene_feasible(config, registry)
    message = str(err.value)
    assert message.startswith("scenes/far.yaml: pose.z: [5.0, 6.0] is too far for 'die'"), message
    assert "can be met only for z in [0.02" in message and "expected a z range reaching below" in message


def test_depths_too_near_to_fit_the_image_fail_with_the_feasible_z_range(registry):
    config = parse_scene_config(with_field("pose.z", [0.01, 0.02]), "scenes/near.yaml")
    with pytest.raises(ConfigError) as err:
        check_scene_feasible(config, registry)
    message = str(err.value)
    assert message.startswith("scenes/near.yaml: pose.z: [0.01, 0.02] is too near for 'die'"), message
    assert "can be met only for z in [0.02" in message and "expected a z range reaching beyond" in message


def test_a_z_range_partly_too_far_is_kept(registry):
    config = parse_scene_config(with_field("pose.z", [0.08, 6.0]), "scenes/partly.yaml")
    assert check_scene_feasible(config, registry).bounds["die"].z == (0.08, 6.0)


def test_too_many_objects_for_the_space_fail_with_the_count_that_fits(registry):
    data = with_field("pose.z", [0.08, 0.085])
    data["objects"]["count"] = [12, 12]
    data["pose"]["max_attempts"] = 40
    config = parse_scene_config(data, "scenes/crowded.yaml")
    with pytest.raises(ConfigError) as err:
        check_scene_feasible(config, registry)
    message = str(err.value)
    assert message.startswith("scenes/crowded.yaml: objects.count: [12, 12]: only "), message
    most = int(message.split("only ")[1].split(" of")[0])
    assert 0 < most < 12
    assert f"expected objects.count max <= {most}, a wider pose.z" in message


def test_a_feasible_scene_passes_the_check(registry):
    config = load_scene_config(REPO / "scenes" / "dice.yaml")
    assert check_scene_feasible(config, registry).bounds["die"].z == (0.15, 0.6)


# ----------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize(
    ("field", "value", "quoted"),
    [("pose.min_in_view", 0, "pose.min_in_view"), ("objects.classes", ["dye"], "objects.classes")],
    ids=["min_in_view_zero", "unknown_class"],
)
def test_render_of_a_bad_scene_exits_2_with_one_line_and_no_traceback(tmp_path, field, value, quoted):
    path = write_scene(tmp_path, with_field(field, value))
    result = run_cli("render", str(path), "--out", str(tmp_path / "out"))
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.startswith(f"synthgen: error: {path}: {quoted}: "), result.stderr
    assert result.stderr.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_render_of_an_infeasible_scene_exits_2_before_writing_anything(tmp_path):
    path = write_scene(tmp_path, with_field("pose.z", [5.0, 6.0]))
    result = run_cli("render", str(path), "--out", str(tmp_path / "out"))
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert f"{path}: pose.z: [5.0, 6.0] is too far for 'die'" in result.stderr
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- property
# hypothesis drives the mutations through the Random it hands each example (st.randoms), so a
# failure is reproduced and shrunk like any hypothesis input.

LEAVES = [None, True, False, 0, 1, -1, 2**70, 0.5, -0.0, 1e308, float("nan"), float("inf"), -float("inf"),
          "", "auto", "die", "builtin", "frustum", "box", ".", "0.5", "a\x00b", "\u00e9"]  # fmt: skip
SECTIONS = ["camera", "objects", "pose", "lighting", "materials", "background", "augmentation", "exposure",
            "output", "render", "name", "seed"]  # fmt: skip


def random_value(rng: random.Random, depth: int = 0):
    """A YAML-like value: a leaf, a short list or a short mapping, at most 3 levels deep."""
    kind = rng.randrange(6) if depth < 3 else 0
    if kind <= 2:
        return rng.choice(LEAVES) if kind else rng.uniform(-1e3, 1e3) if rng.random() < 0.5 else rng.randint(-99, 99)
    if kind == 3:
        return [random_value(rng, depth + 1) for _ in range(rng.randrange(5))]
    keys = SECTIONS + ["z", "count", "classes", "K", "width", "min_in_view", "x"]
    return {rng.choice(keys): random_value(rng, depth + 1) for _ in range(rng.randrange(5))}


def field_paths(data, prefix=()):
    """Every key path of a nested mapping (sections and their fields)."""
    for key, value in data.items():
        yield (*prefix, key)
        if isinstance(value, dict):
            yield from field_paths(value, (*prefix, key))


def mutated_scene(rng: random.Random):
    """smoke.yaml with one to three fields replaced, deleted or added, or (1 in 4) a random mapping."""
    if rng.random() < 0.25:
        return {rng.choice(SECTIONS): random_value(rng, 1) for _ in range(rng.randrange(7))}
    data = copy.deepcopy(SMOKE)
    for _ in range(rng.randint(1, 3)):
        path = rng.choice(sorted(field_paths(data), key=str))
        node = data
        for key in path[:-1]:
            node = node[key]
        if rng.random() < 0.25:
            del node[path[-1]]
        elif rng.random() < 0.2:
            node[rng.choice(SECTIONS)] = random_value(rng, 1)
        else:
            node[path[-1]] = random_value(rng)
    return data


class _Hang(Exception):
    pass


def within(seconds: float, fn, *args):
    """fn(*args), failing the test instead of hanging when it runs past `seconds`."""

    def alarm(signum, frame):
        raise _Hang(f"{fn.__name__} ran past {seconds} s on {args!r:.300}")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        return fn(*args)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@settings(max_examples=250, deadline=None)
@given(rng=st.randoms(use_true_random=False))
def test_no_mapping_makes_the_parser_hang_or_raise_anything_but_config_error(rng):
    data = mutated_scene(rng)
    try:
        within(5.0, parse_scene_config, data, "scenes/fuzz.yaml", ["die"])
    except ConfigError as exc:
        assert str(exc).startswith("scenes/fuzz.yaml: "), exc
        assert "\n" not in str(exc) and len(str(exc)) < 2000, exc


@settings(max_examples=90, deadline=None)
@given(rng=st.randoms(use_true_random=False), spliced=st.booleans())
def test_no_file_makes_the_loader_hang_or_raise_anything_but_config_error(tmp_path_factory, rng, spliced):
    path = tmp_path_factory.mktemp("fuzz") / "fuzz.yaml"
    smoke_text = (REPO / "scenes" / "smoke.yaml").read_text()
    if spliced:  # the file's text cut or spliced at random: YAML syntax errors, odd scalars
        a, b = sorted(rng.randrange(len(smoke_text)) for _ in range(2))
        text = smoke_text[:a] + rng.choice(["", ":", "[", "- ", "!!", "&a", "*a", "\t", "{"]) + smoke_text[b:]
    else:
        text = yaml.safe_dump(mutated_scene(rng), allow_unicode=True)
    path.write_text(text)
    try:
        within(5.0, load_scene_config, path, False)
    except ConfigError as exc:
        assert str(exc).startswith(f"{path}: "), exc


@pytest.mark.slow
def test_render_with_a_background_folder_of_only_broken_photos_exits_2_before_writing(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "a.jpg").write_bytes(b"\xff\xd8 not a jpeg at all" * 20)
    (photos / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(50))
    scene = write_scene(tmp_path, with_field("background.source", str(photos)))
    out = tmp_path / "out"
    proc = run_cli("render", str(scene), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert str(photos) in proc.stderr and "usable" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
