"""Tracer throughput on the full MicroScene against embreex called bare on the same rays.

Primary rays: MISI's field of regard from its stand (scene azimuth 45-135 deg,
elevation -5 to -40 deg). Shadow rays: from the primary hits toward the sun
of the thesis's 1000 collection (zenith 53.32 deg, scene azimuth 68.07 deg),
with leaves and needles transmitting. Sky rays: cosine-weighted rays from a
subset of the primary hits. "Bare" is one embreex call on the same ray batch
and the same scene arrays (INTERSECT with output=1 for primary, OCCLUDED for
shadow and sky); ours calls the same Embree library through ``sim.embree`` and
adds NULL re-casts, maps, normals and transmission, and for shadow and sky
rays also makes the rays from the points (bare gets them ready-made). Each
pair is timed alternately after one warm-up call each, best of REPEAT. Prints
name=value lines, the headline ratio_vs_bare (total bare time over total our
time, all three kinds) last.
"""

from __future__ import annotations

import resource
import time

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from controller.config import config_path, load
from sim.pose import look_direction
from sim.scene.build import build_scene
from sim.scene.config import SceneConfig
from sim.tracer import Tracer

SENSOR = np.array([-30.5, -0.5, 16.46])
TRANSMITTING = {"conifer_needle": 0.2, "pine_top": 0.2, "deciduous_leaf": 0.4, "grass_blade": 0.3}


REPEAT = 7


def _bare_embreex(scene):
    """embreex on the scene's arrays, called directly (not in Embree's robust mode, as the tracer's own scene)."""
    bare = rtcore_scene.EmbreeScene(robust=False)
    TriangleMesh(bare, np.ascontiguousarray(scene.vertices, np.float32), np.ascontiguousarray(scene.faces, np.int32))
    return bare


def timed_pair(bare_fn, ours_fn, repeat=REPEAT):
    """Best-of-``repeat`` seconds of bare and ours, alternated so both see the same load; ours' last result.

    One untimed warm-up call each first (caches, page mappings, lazy state).
    The machine is shared: the minimum is the least disturbed of the runs.
    """
    bare_fn()
    out = ours_fn()
    tb, to = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        bare_fn()
        tb.append(time.perf_counter() - t)
        t = time.perf_counter()
        out = ours_fn()
        to.append(time.perf_counter() - t)
    return min(tb), min(to), out


def main():
    cfg = load(config_path("scenes", "microscene.toml"), SceneConfig)
    t = time.perf_counter()
    scene = build_scene(cfg)
    build_s = time.perf_counter() - t
    tau = np.array([TRANSMITTING.get(m, 0.0) for m in scene.material_names])
    t = time.perf_counter()
    tracer = Tracer(scene, tau)
    bvh_s = time.perf_counter() - t
    bare = _bare_embreex(scene)
    print(f"triangles={scene.n_triangles}")
    print(f"repeats={REPEAT}")
    print(f"build_s={build_s:.3f}")
    print(f"bvh_s={bvh_s:.3f}")

    az, el = np.meshgrid(np.linspace(45, 135, 1000), np.linspace(-5, -40, 500))
    D = look_direction(az.ravel(), el.ravel()).astype(np.float32)
    O = np.broadcast_to(SENSOR.astype(np.float32), D.shape).copy()
    tracer.trace(O[:1000], D[:1000])  # compile the kernels outside the timing
    tb_p, to_p, hits = timed_pair(lambda: bare.run(O, D, output=1), lambda: tracer.trace(O, D))
    print(f"primary_rays={len(D)}")
    print(f"primary_bare_mrays_s={len(D) / tb_p / 1e6:.3f}")
    print(f"primary_ours_mrays_s={len(D) / to_p / 1e6:.3f}")

    zen, saz = np.radians(53.318248), np.radians(68.070033)
    sun = np.array([np.sin(zen) * np.sin(saz), np.sin(zen) * np.cos(saz), np.cos(zen)])
    P, N = hits.point[hits.hit], hits.normal[hits.hit]
    Os, Ds, cos = tracer._surface_rays(P, N, 0, sun=sun)
    lit = cos > 0
    Osb, Ds = Os[lit], Ds[lit]
    tb_s, to_s, vis = timed_pair(lambda: bare.run(Osb, Ds, query="OCCLUDED"), lambda: tracer.sun_visibility(P, N, sun))
    print(f"shadow_rays={int(lit.sum())}")
    print(f"shadow_bare_mrays_s={lit.sum() / tb_s / 1e6:.3f}")
    print(f"shadow_ours_mrays_s={lit.sum() / to_s / 1e6:.3f}")
    print(f"sun_visibility_mean={vis.mean():.4f}")

    k, n_sky = 16, 20000
    pick = np.random.default_rng(1).choice(len(P), n_sky, replace=False)
    Pk, Nk = P[pick], N[pick]
    Ok, Dk, _ = tracer._surface_rays(Pk, Nk, k, np.random.default_rng(2))
    tb_k, to_k, F = timed_pair(lambda: bare.run(Ok, Dk, query="OCCLUDED"),
                               lambda: tracer.sky_view(Pk, Nk, k, np.random.default_rng(2)))
    print(f"sky_rays={len(Dk)}")
    print(f"sky_bare_mrays_s={len(Dk) / tb_k / 1e6:.3f}")
    print(f"sky_ours_mrays_s={len(Dk) / to_k / 1e6:.3f}")
    print(f"sky_view_mean={F.mean():.4f}")

    print(f"primary_ratio={tb_p / to_p:.3f}")
    print(f"shadow_ratio={tb_s / to_s:.3f}")
    print(f"sky_ratio={tb_k / to_k:.3f}")
    print(f"peak_mem_mb={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")
    print(f"ratio_vs_bare={(tb_p + tb_s + tb_k) / (to_p + to_s + to_k):.3f}")


if __name__ == "__main__":
    main()
