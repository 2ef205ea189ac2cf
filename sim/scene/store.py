"""A built scene kept in the site's cache: built once per scene config and code, read back by later hours.

``build_scene`` of the MicroScene takes ~0.2 s (its noise maps, grass and trees) every hour, in every
process that renders; reading its ~28 MB back takes ~0.02 s. The file is
``<folder>/scene-<key>.pkl``, written atomically (temporary file + rename); ``key`` hashes the scene config,
the seed, whether the truth-only objects are in, numpy's version (the maps' random streams and FFTs) and the
source of every ``sim.scene`` module, so any change to what builds the scene builds it again. An unreadable
file is reported in one line on stderr, removed and built again.

The file is a pickle: the site's cache folder is this system's own (as its sky cache is), not a place others
write to.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import sys
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from sim.scene.build import Scene, build_scene
from sim.scene.config import SceneConfig


@lru_cache(maxsize=1)
def _code_digest() -> str:
    """The sources of every ``sim.scene`` module (what builds a scene from its config)."""
    h = hashlib.sha256(np.__version__.encode())
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def scene_file(folder: Path, cfg: SceneConfig, *, seed: int, include_truth_only: bool) -> Path:
    """Where the scene of ``cfg`` (this seed, with or without the truth-only objects) is kept in ``folder``."""
    h = hashlib.sha256(_code_digest().encode())
    h.update(pickle.dumps((cfg, int(seed), bool(include_truth_only)), protocol=5))
    return Path(folder) / f"scene-{h.hexdigest()[:24]}.pkl"


def _read(path: Path) -> Scene | None:
    """The scene kept at ``path``; None if there is none, or if it is unreadable (then reported and removed)."""
    try:
        with open(path, "rb") as f:
            scene = pickle.load(f)
        if not isinstance(scene, Scene):
            raise ValueError(f"it holds a {type(scene).__name__}, not a Scene")
        return scene
    except FileNotFoundError:
        return None
    except Exception as e:  # noqa: BLE001 - any unreadable file is built again, whatever pickle raised
        print(f"scene cache: {path} is unreadable ({type(e).__name__}: {e}); the scene will be built again",
              file=sys.stderr, flush=True)
        path.unlink(missing_ok=True)
        return None


def _write(path: Path, scene: Scene) -> None:
    """Keep ``scene`` at ``path`` atomically (a temporary file beside it, then renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".scene-", suffix=".pkl.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(scene, f, protocol=5)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def cached_scene(folder: Path, cfg: SceneConfig, *, seed: int, include_truth_only: bool) -> Scene:
    """The scene of ``cfg`` from ``folder`` if it is there, else built (``build_scene``) and kept there."""
    path = scene_file(folder, cfg, seed=seed, include_truth_only=include_truth_only)
    scene = _read(path)
    if scene is None:
        scene = build_scene(cfg, include_truth_only=include_truth_only, seed=seed)
        _write(path, scene)
    return scene
