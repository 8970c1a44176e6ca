"""The mesh facts cache: measured once per mesh content, read back exactly, and what it buys
(a worker's sampler geometry without importing trimesh)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synthgen.assets import facts_cache
from synthgen.assets.facts_cache import cached_fact, mesh_digest

REPO = Path(__file__).resolve().parents[1]


def _facts_under(monkeypatch, root: Path) -> None:
    """Facts files under ROOT/mesh_facts (built meshes stay in the machine's cache)."""
    monkeypatch.setattr(facts_cache, "_facts_path", lambda digest: root / "mesh_facts" / f"{digest}.json")
    monkeypatch.setattr(facts_cache, "_READ", {})


@pytest.fixture
def cache(tmp_path, monkeypatch):
    _facts_under(monkeypatch, tmp_path)
    return tmp_path


def _tetrahedron(scale: float = 1.0):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) * scale
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


class Counter:
    def __init__(self, value):
        self.value, self.calls = value, 0

    def __call__(self):
        self.calls += 1
        return self.value


def test_a_fact_is_measured_once_and_read_back_bit_for_bit_by_a_new_process(cache):
    v, f = _tetrahedron()
    value = 0.1 + 0.2  # not a short decimal: the round trip must be exact
    measure = Counter(value)
    assert cached_fact(mesh_digest(v, f), "diameter", measure) == value
    assert cached_fact(mesh_digest(v, f), "diameter", measure) == value
    assert measure.calls == 1
    facts_cache._READ.clear()  # as a fresh process: only the file is left
    again = Counter(-1.0)
    assert cached_fact(mesh_digest(v, f), "diameter", again) == value
    assert again.calls == 0
    files = list((cache / "mesh_facts").glob("*.json"))
    assert [p.stem for p in files] == [mesh_digest(v, f)]
    assert json.loads(files[0].read_text()) == {"diameter": value}


def test_facts_of_one_mesh_share_its_file_and_another_mesh_is_measured_anew(cache):
    v, f = _tetrahedron()
    cached_fact(mesh_digest(v, f), "diameter", Counter(1.5))
    cached_fact(mesh_digest(v, f), "is_volume", Counter(True))
    facts_cache._READ.clear()
    assert json.loads((cache / "mesh_facts" / f"{mesh_digest(v, f)}.json").read_text()) == {
        "diameter": 1.5,
        "is_volume": True,
    }
    moved = v.copy()
    moved[3, 2] += 1e-12  # any change of content is another mesh
    other = Counter(2.5)
    assert cached_fact(mesh_digest(moved, f), "diameter", other) == 2.5 and other.calls == 1
    assert mesh_digest(moved, f) != mesh_digest(v, f)
    flipped = Counter(False)
    assert cached_fact(mesh_digest(v, f[:, ::-1]), "is_volume", flipped) is False and flipped.calls == 1
    # Same content in other dtypes is the same mesh.
    assert mesh_digest(v.astype(np.float32).astype(np.float64), f.astype(np.int32)) == mesh_digest(v, f)


def test_an_unreadable_facts_file_is_measured_again_and_rewritten(cache, caplog):
    v, f = _tetrahedron()
    path = cache / "mesh_facts" / f"{mesh_digest(v, f)}.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"diameter": 1.')  # a torn write
    measure = Counter(1.25)
    with caplog.at_level(logging.WARNING, logger="synthgen.assets.facts_cache"):
        assert cached_fact(mesh_digest(v, f), "diameter", measure) == 1.25
    assert measure.calls == 1
    assert str(path) in caplog.text and "measured again" in caplog.text
    assert json.loads(path.read_text()) == {"diameter": 1.25}


def test_a_cache_that_cannot_be_written_still_gives_the_measured_value(tmp_path, monkeypatch):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    _facts_under(monkeypatch, blocker)  # mesh_facts/ cannot be made under a file
    v, f = _tetrahedron()
    assert cached_fact(mesh_digest(v, f), "diameter", Counter(3.0)) == 3.0


def test_sampler_geometry_takes_the_cached_facts_equal_to_measuring(cache):
    from synthgen.assets.measure import mesh_diameter
    from synthgen.assets.registry import load_registry
    from synthgen.scene.poses import _is_volume, object_geometry

    registry = load_registry()
    geom = object_geometry(registry, "die")
    facts_cache._READ.clear()
    again = object_geometry(registry, "die")
    assert (again.closed, again.diameter) == (geom.closed, geom.diameter)
    assert geom.closed is _is_volume(geom.vertices, geom.faces) is True
    assert geom.diameter == mesh_diameter(geom.vertices)
    facts = json.loads((cache / "mesh_facts" / f"{mesh_digest(geom.vertices, geom.faces)}.json").read_text())
    assert facts == {"is_volume": True, "diameter": geom.diameter}


_DRAW = """
import sys
from synthgen.scene.config import load_scene_config
from synthgen.scene.sampler import SceneSampler
sampler = SceneSampler(load_scene_config("scenes/dice.yaml"))
counts = [len(sampler.sample(0, i).objects) for i in range(6)]
assert max(counts) >= 2, counts  # the collision test ran, with its inner radii
print("trimesh" in sys.modules)
"""


def test_a_worker_with_a_warm_cache_draws_scenes_without_importing_trimesh():
    """The point of the cache: trimesh's import is 1-2 s of every fresh worker."""

    def draw() -> bool:
        out = subprocess.run([sys.executable, "-c", _DRAW], cwd=REPO, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        return out.stdout.split()[-1] == "True"

    draw()  # warms the cache if this machine's is cold
    assert draw() is False
