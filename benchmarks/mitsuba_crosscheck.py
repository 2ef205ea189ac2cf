"""Cross-check of our radiometry against Mitsuba 3 (an independent renderer) on a small exported scene.

The scene (a ground plane, three boxes and a free-standing wall, built with
``sim.scene.build.scene_from_parts``) is exported face for face as PLY meshes,
one per material, each a two-sided Lambertian BSDF with a flat (wavelength-
independent) reflectance. Light: a sun (``directional`` emitter, irradiance
E_sun normal to the beam) and a uniform sky (``constant`` emitter, radiance
L_sky, i.e. horizontal diffuse irradiance E_d = pi L_sky). Mitsuba renders in
``scalar_spectral`` onto a one-band ``specfilm`` (545-555 nm, flat
response), so each pixel is the band's mean radiance with no colour-matching
noise (specfilm integrates over the band, so its value is divided by the
10 nm width); with flat spectra that is the radiance at any wavelength. Our side traces Mitsuba's own
pinhole rays through the pixel centres (``sensor.sample_ray``), then ``sim.radiometry.radiance`` with
our tracer's ``sun_visibility`` and ``sky_view`` (F from cosine rays).

Comparisons (relative errors, per pixel, on pixels whose 3x3 neighbourhood
is one surface and one lighting class, so pixel-footprint averaging at edges
does not count):

- lit pixels, ours vs Mitsuba ``path`` with ``max_depth=2`` (emitter ->
  surface -> camera: exactly the single-scattering physics we model): the
  headline, goal within 2 %;
- shadowed pixels, the same pair (sky term only);
- both classes against Mitsuba with all bounces (``max_depth=-1``): the
  difference is interreflection, which our single-bounce + F model leaves
  out unless the (1 - F) L_b term is on;
- both classes with our one-bounce background term (L_b from
  ``Tracer.background`` hits lit by sun and sky) against ``max_depth=3``;
- both classes with F from the twin's sky cache (``sim.sky_cache``: rays from
  the centroid of the texel a hit falls in, not from the hit) against the same
  ``max_depth=2`` images (``*_sky_cache_depth2_*``).

Mitsuba's own per-pixel noise (``*_mitsuba_depth2_noise_median_rel``, from
two renders with different seeds) is the floor under the median errors.

Mitsuba is a benchmark-only dependency (PyPI ``mitsuba``). Prints
name=value lines, the headline ``lit_median_rel_err`` last.
"""

from __future__ import annotations

import os
import sys

# Run as a script, this folder comes first on sys.path, where another benchmark's name can shadow a package
# (a benchmarks/coverage.py hid the coverage package that numba imports): this script imports nothing from it.
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from sim.radiometry import radiance  # noqa: E402
from sim.scene.build import scene_from_parts  # noqa: E402
from sim.scene.mesh import box, quad  # noqa: E402
from sim.sky_cache import SkyBake, TexelGeometry, TexelStore, scene_key  # noqa: E402
from sim.tracer import Tracer  # noqa: E402

mi.set_variant("scalar_spectral")

REFLECTANCE = {"dirt": 0.20, "concrete": 0.45, "shed_wall": 0.60, "metal": 0.30}
E_SUN = 900.0  # [W m-2 (um-1)] normal to the beam; flat spectrum
L_SKY = 25.0  # [W m-2 sr-1 (um-1)] uniform sky; E_d = pi L_SKY on a horizontal plane
SUN_ZENITH_DEG, SUN_AZIMUTH_DEG = 40.0, 130.0  # azimuth clockwise from +y
WIDTH, HEIGHT, FOV_DEG = 128, 96, 55.0
CAMERA = dict(origin=(-11.0, -9.0, 6.5), target=(0.5, 0.5, 0.6), up=(0.0, 0.0, 1.0))
BAND = ((545.0, 1.0), (555.0, 1.0))  # one flat 10 nm band: wavelengths drawn from it, no colour noise
# Mitsuba's path tracer picks one of the two emitters per sample, so a lit pixel's sun term is a coin
# flip: its noise ~ 1/sqrt(spp). Depth 2 is rendered twice (the difference measures that noise).
SPP, SPP_DEPTH2, SKY_RAYS, BG_RAYS, BG_SKY_RAYS = 1024, 2048, 1024, 64, 64


def build_scene():
    ground = quad([(-40, -40, 0), (40, -40, 0), (40, 40, 0), (-40, 40, 0)], "dirt", 4, 4)
    parts = [(ground, "ground", "terrain"),
             (box((2.0, 3.0, 1.6), "concrete", (0.0, 0.0, 0.8)), "box_a", "objects"),
             (box((1.2, 1.2, 2.8), "metal", (3.5, -1.5, 1.4)), "box_b", "objects"),
             (box((1.0, 2.0, 0.6), "concrete", (-2.5, 3.0, 0.3)), "box_c", "objects"),
             (quad([(2.0, 3.0, 0), (6.0, 3.0, 0), (6.0, 3.0, 2.5), (2.0, 3.0, 2.5)], "shed_wall"), "wall", "objects")]
    return scene_from_parts([(p, name, group, None) for p, name, group in parts])


def sun_direction():
    z, a = np.radians(SUN_ZENITH_DEG), np.radians(SUN_AZIMUTH_DEG)
    return np.array([np.sin(z) * np.sin(a), np.sin(z) * np.cos(a), np.cos(z)])


def mitsuba_scene(scene, folder: Path, max_depth: int, spp: int):
    d = {"type": "scene",
         "integrator": {"type": "path", "max_depth": max_depth},
         "sensor": {"type": "perspective", "fov": FOV_DEG, "fov_axis": "x",
                    "to_world": mi.ScalarTransform4f().look_at(**CAMERA),
                    "sampler": {"type": "independent", "sample_count": spp},
                    "film": {"type": "specfilm", "width": WIDTH, "height": HEIGHT, "rfilter": {"type": "box"},
                             "band": {"type": "spectrum", "value": list(BAND)}}},
         "sun": {"type": "directional", "direction": (-sun_direction()).tolist(),
                 "irradiance": {"type": "uniform", "value": E_SUN}},
         "sky": {"type": "constant", "radiance": {"type": "uniform", "value": L_SKY}}}
    for k, name in enumerate(scene.material_names):
        sel = scene.face_material == k
        if not sel.any():
            continue
        path = folder / f"{name}.ply"
        trimesh.Trimesh(scene.vertices.astype(np.float64), scene.faces[sel], process=False).export(path)
        d[name] = {"type": "ply", "filename": str(path), "face_normals": True,
                   "bsdf": {"type": "twosided", "material": {"type": "diffuse", "reflectance":
                                                             {"type": "uniform", "value": REFLECTANCE[name]}}}}
    return mi.load_dict(d)


def pixel_rays(mscene):
    sensor = mscene.sensors()[0]
    O, D = np.empty((HEIGHT * WIDTH, 3)), np.empty((HEIGHT * WIDTH, 3))
    for i in range(HEIGHT):
        for j in range(WIDTH):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.ScalarPoint2f((j + 0.5) / WIDTH, (i + 0.5) / HEIGHT),
                                       mi.ScalarPoint2f(0.5, 0.5))
            O[i * WIDTH + j], D[i * WIDTH + j] = np.array(ray.o), np.array(ray.d)
    return O, D


def render(mscene, seed=0):
    """Band-mean radiance per pixel: specfilm integrates radiance times the response over wavelength [nm]."""
    width_nm = BAND[-1][0] - BAND[0][0]
    return np.array(mi.render(mscene, seed=seed), float).reshape(HEIGHT, WIDTH) / width_nm


def surface_radiance(tracer, r_mat, hits, sun, rng, sky_rays, background=None):
    vis = tracer.sun_visibility(hits.point, hits.normal, sun)
    F = tracer.sky_view(hits.point, hits.normal, sky_rays, rng)
    cos = hits.normal.astype(float) @ sun
    L = radiance(r_mat[hits.material][:, None], cos, vis, F, [E_SUN], [np.pi * L_SKY], background=background)
    return L[:, 0], vis, F


def pixel_angle(D) -> float:
    """The angle [rad] between neighbouring pixels' rays at the image centre."""
    c = (HEIGHT // 2) * WIDTH + WIDTH // 2
    return float(np.arccos(np.clip(D[c] @ D[c + 1], -1.0, 1.0)))


def surface_radiance_cached(tracer, r_mat, hits, sun, directions, texel_rad):
    """``surface_radiance`` with F from the sky cache's texels (in memory) instead of rays from each hit."""
    bake = SkyBake(rays=255)
    geo = TexelGeometry(tracer.scene, texel_rad, bake)
    store = TexelStore(scene_key(tracer.scene, texel_rad, bake), bake.rays, None)
    tex = geo.texels_of(store, hits.face, hits.point, directions, hits.t,
                        lambda new: tracer.first_materials(*geo.rays(new)))
    F = tex.sky[tex.row] / bake.rays
    vis = tracer.sun_visibility(hits.point, hits.normal, sun)
    cos = hits.normal.astype(float) @ sun
    return radiance(r_mat[hits.material][:, None], cos, vis, F, [E_SUN], [np.pi * L_SKY])[:, 0]


def subset(hits, idx):
    return type(hits)(**{k: getattr(hits, k)[idx] for k in hits.__dataclass_fields__})


def one_bounce_background(tracer, r_mat, hits, sun, rng):
    """L_b per hit: mean radiance (sun + sky, single bounce) of what its cosine rays hit that is not sky."""
    _, bg = tracer.background(hits.point, hits.normal, BG_RAYS, rng)
    Lb_hit = np.zeros(len(bg.hit))
    idx = np.flatnonzero(bg.hit)
    Lb_hit[idx], _, _ = surface_radiance(tracer, r_mat, subset(bg, idx), sun, rng, BG_SKY_RAYS)
    blocked = bg.hit.reshape(len(hits.hit), BG_RAYS)
    n_blocked = blocked.sum(axis=1)
    return np.where(n_blocked > 0, Lb_hit.reshape(blocked.shape).sum(axis=1) / np.maximum(n_blocked, 1), 0.0)


def interior(key):
    """Pixels whose 3x3 neighbourhood has the same key (one surface, one lighting class)."""
    k = key.reshape(HEIGHT, WIDTH)
    ok = np.zeros_like(k, bool)
    c = k[1:-1, 1:-1]
    same = np.ones_like(c, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            same &= k[1 + di:HEIGHT - 1 + di, 1 + dj:WIDTH - 1 + dj] == c
    ok[1:-1, 1:-1] = same
    return ok.ravel()


def rel(ours, ref, sel):
    e = (ours[sel] - ref[sel]) / ref[sel]
    return np.median(np.abs(e)), np.percentile(np.abs(e), 95), np.median(e)


def main():
    scene = build_scene()
    tracer = Tracer(scene)
    sun = sun_direction()
    r_mat = np.array([REFLECTANCE[m] for m in scene.material_names])
    print(f"triangles={scene.n_triangles}")
    print(f"pixels={WIDTH * HEIGHT}")
    print(f"spp={SPP}")
    print(f"spp_depth2={2 * SPP_DEPTH2}")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        m2 = mitsuba_scene(scene, Path(tmp), 2, SPP_DEPTH2)
        m3, mall = (mitsuba_scene(scene, Path(tmp), d, SPP) for d in (3, -1))
        O, D = pixel_rays(m2)
        img2a, img2b = render(m2, 1).ravel(), render(m2, 11).ravel()
        img2, img3, imgall = 0.5 * (img2a + img2b), render(m3, 2).ravel(), render(mall, 3).ravel()
        print(f"mitsuba_s={time.perf_counter() - t:.1f}")

    t = time.perf_counter()
    rng = np.random.default_rng(0)
    hits = tracer.trace(O, D)
    h = np.flatnonzero(hits.hit)
    L, vis, L_bounce = np.full(len(O), L_SKY), np.zeros(len(O)), np.full(len(O), L_SKY)
    on = subset(hits, h)
    F = np.ones(len(O))
    L[h], vis[h], F[h] = surface_radiance(tracer, r_mat, on, sun, rng, SKY_RAYS)
    Lb = one_bounce_background(tracer, r_mat, on, sun, rng)
    L_bounce[h], _, _ = surface_radiance(tracer, r_mat, on, sun, np.random.default_rng(1), SKY_RAYS, background=Lb)
    print(f"ours_s={time.perf_counter() - t:.1f}")

    miss = ~hits.hit
    print(f"miss_pixels={int(miss.sum())}")
    nrm = np.round(hits.normal.astype(float), 3) @ np.array([1.0, 1e3, 1e6])
    lit_key = np.where(hits.hit, (hits.object + 1) * 10 + (vis > 0.5), -1) * 1e10 + nrm
    inner_any = interior(lit_key)
    inner = inner_any & hits.hit
    lit, shade = inner & (vis == 1.0), inner & (vis == 0.0)
    sky = inner_any & miss
    print(f"sky_pixels_max_rel_err={np.max(np.abs(img2[sky] / L_SKY - 1)) if sky.any() else 0.0:.2e}")
    print(f"lit_pixels={int(lit.sum())}")
    print(f"shadow_pixels={int(shade.sum())}")
    for name, sel in (("lit", lit), ("shadow", shade)):
        noise = np.median(np.abs(img2a[sel] - img2b[sel]) / (img2a[sel] + img2b[sel]))
        print(f"{name}_mitsuba_depth2_noise_median_rel={noise:.4f}")
        # Our sky term's Monte Carlo error: F from SKY_RAYS cosine rays, relative to the whole radiance.
        sky_part = r_mat[hits.material[sel]] * F[sel] * L_SKY / L[sel]
        f_noise = 0.6745 * np.sqrt(F[sel] * (1 - F[sel]) / SKY_RAYS) / np.maximum(F[sel], 1e-9) * sky_part
        print(f"{name}_ours_sky_noise_median_rel={np.median(f_noise):.4f}")
        med, p95, bias = rel(L, img2, sel)
        print(f"{name}_depth2_median_rel_err={med:.4f}")
        print(f"{name}_depth2_p95_rel_err={p95:.4f}")
        print(f"{name}_depth2_median_signed_err={bias:+.4f}")
        med, _, bias = rel(L, imgall, sel)
        print(f"{name}_allbounces_vs_single_median_signed_err={bias:+.4f}")
        med, _, bias = rel(L_bounce, img3, sel)
        print(f"{name}_depth3_vs_onebounce_median_rel_err={med:.4f}")
        print(f"{name}_depth3_vs_onebounce_median_signed_err={bias:+.4f}")
        med, _, bias = rel(L_bounce, imgall, sel)
        print(f"{name}_allbounces_vs_onebounce_median_signed_err={bias:+.4f}")
    # The same with F from the twin's sky cache (``sim.sky_cache``: rays cast from the texel each hit falls in,
    # texels of ~2 pixel footprints here, the most rays a texel takes), against the same Mitsuba images.
    L_cached = np.full(len(O), L_SKY)
    L_cached[h] = surface_radiance_cached(tracer, r_mat, on, sun, D[h], pixel_angle(D))
    for name, sel in (("lit", lit), ("shadow", shade)):
        med, _, bias = rel(L_cached, img2, sel)
        print(f"{name}_sky_cache_depth2_median_rel_err={med:.4f}")
        print(f"{name}_sky_cache_depth2_median_signed_err={bias:+.4f}")
    print(f"lit_median_rel_err={rel(L, img2, lit)[0]:.4f}")


if __name__ == "__main__":
    main()
