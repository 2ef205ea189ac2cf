"""``sim.scene.store``: a built scene kept in the site's cache is the scene a fresh build gives, is read back
instead of built, follows the config and the seed, and an unreadable file is reported in one line and built
again."""

from dataclasses import replace

import numpy as np
import pytest

import sim.scene.store as store
from controller.config import config_path, load
from sim.scene.build import build_scene
from sim.scene.config import SceneConfig


@pytest.fixture(scope="module")
def cfg() -> SceneConfig:
    return load(config_path("scenes", "microscene.toml"), SceneConfig)


def _same(a, b):
    for k in ("vertices", "faces", "uvs", "face_material", "face_object", "face_material_map"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert a.material_names == b.material_names and a.object_names == b.object_names
    assert np.array_equal(a.material_maps.data, b.material_maps.data)


def test_a_kept_scene_is_the_built_one_and_is_read_back_not_built(cfg, tmp_path, monkeypatch):
    fresh = build_scene(cfg, seed=0)
    kept = store.cached_scene(tmp_path, cfg, seed=0, include_truth_only=False)
    _same(kept, fresh)
    (path,) = tmp_path.glob("scene-*.pkl")

    def no_build(*args, **kwargs):
        raise AssertionError("built again")

    monkeypatch.setattr(store, "build_scene", no_build)
    _same(store.cached_scene(tmp_path, cfg, seed=0, include_truth_only=False), fresh)
    assert list(tmp_path.glob("scene-*.pkl")) == [path]


def test_the_file_follows_the_config_the_seed_and_the_truth_only_objects(cfg, tmp_path):
    base = store.scene_file(tmp_path, cfg, seed=0, include_truth_only=False)
    assert store.scene_file(tmp_path, cfg, seed=0, include_truth_only=False) == base
    assert store.scene_file(tmp_path, cfg, seed=1, include_truth_only=False) != base
    assert store.scene_file(tmp_path, cfg, seed=0, include_truth_only=True) != base
    terrain = replace(cfg.terrain, height_scale_m=cfg.terrain.height_scale_m * 1.01)
    assert store.scene_file(tmp_path, replace(cfg, terrain=terrain), seed=0, include_truth_only=False) != base


def test_an_unreadable_scene_file_is_reported_in_one_line_and_built_again(cfg, tmp_path, capsys):
    path = store.scene_file(tmp_path, cfg, seed=0, include_truth_only=False)
    path.write_bytes(b"not a pickle")
    scene = store.cached_scene(tmp_path, cfg, seed=0, include_truth_only=False)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("scene cache: ") and str(path) in err[0] and "unreadable" in err[0]
    _same(scene, build_scene(cfg, seed=0))
    _same(store.cached_scene(tmp_path, cfg, seed=0, include_truth_only=False), scene)   # written again
