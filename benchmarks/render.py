"""A full MISI panorama rendered by ``render_to`` (controller.processing.render), 2 workers, against Mitsuba 3.

Ours: the whole twin as ``microscene render`` makes it (1600 open lines x 800 samples x 70 bands plus 50 dark
lines at each end, 3x3 sub-samples per pixel, a sun shadow ray per hit and the background rays of the site's
sky cache, the atmosphere, PSF, noise and counts, ENVI files) on 2 threads (Dask's threaded scheduler), from a
context built here as the collection would log it: MISI from ``configs/sensors/misi.toml``, the mount of
``configs/collection/hourly.toml``, the turntable at one IFOV per line from the start angle, 20 Hz line times
from 2003-08-28 10:00 EDT (14:00 UTC), a default atmosphere and the MicroScene of
``configs/scenes/microscene.toml``.

Mitsuba 3 (``scalar_rgb``, all cores): the same triangles (one PLY per material, opaque: Mitsuba has no
material-map NULL texels, so it does not re-cast through canopy holes), each line a ``perspective`` sensor
at the aperture with the line's yaw, 1 x 800 pixels over the same 45 deg (Mitsuba's pixels are uniform in
tangent, ours in angle), all lines in one ``batch`` sensor, the ``stratified`` sampler at 9 spp (3x3 per pixel),
the ``direct`` integrator with 1 emitter sample and 16 BSDF (cosine) samples per hit, the sun as a
``directional`` emitter and a ``constant`` sky; 3 colour channels, no atmosphere, no sensor model. It renders
``MITSUBA_LINES`` lines spread over the scan and is extrapolated per line to the 1600 (printed as such).

Ours renders two hours of one site: the first with the site's sky cache empty (``sim.sky_cache``: background
rays cast per surface texel as the hour meets them, and packed into one table at the hour's end,
``full_panorama_s``), then the next hour (the sun an hour on; ``second_hour_s``), which maps the packed cache
and traces only the primary and shadow rays. Each hour runs in a
fresh process, as ``microscene process`` gives each record: the world is built and the cache and the kernels
loaded inside the timed call, every hour.

Before either, a child process compiles the numba kernels into their on-disk cache (``jit_warmup_s``, once per
checkout: a fresh clone's first render pays it, later ones load the kernels).

Prints ``name=value`` lines; ``full_panorama_s`` and ``second_hour_s`` (wall times of ours, counts included),
then the headline ``ratio_mitsuba_over_ours`` (Mitsuba's time over our first hour's) last.
"""

from __future__ import annotations

import os
import sys

# Run as a script, this folder comes first on sys.path, where another benchmark's name can shadow a package


# (a benchmarks/coverage.py hid the coverage package that numba imports): this script imports nothing from it.
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

# One BLAS thread in this process, as distributed gives its workers: on 2 shared cores OpenBLAS's threads spin
# against the other work, and the counts stage (correlated noise) ran 13x slower with them (7 s -> 95 s).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json  # noqa: E402
import subprocess  # noqa: E402
from dataclasses import replace  # noqa: E402
import tempfile  # noqa: E402
import runpy  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from controller.collection.collection_config import CollectionConfig  # noqa: E402
from controller.config import config_path, load  # noqa: E402
from controller.processing.render import render_to  # noqa: E402
from sim.atmosphere import Atmosphere  # noqa: E402
from sim.instrument import Instrument  # noqa: E402
from sim.pose import look_direction, mount_pose  # noqa: E402
from sim.render import RenderContext, SceneWorld, _scan, _trace_line, counts_lines, render_lines  # noqa: E402
from sim.scene.config import SceneConfig  # noqa: E402
from sim.site import Site  # noqa: E402
from sim.sky_cache import SkyBake  # noqa: E402
# By its file: on sys.path this folder's drivers.py and validation.py would shadow the packages.
PeakMemory = runpy.run_path(str(Path(__file__).with_name("peak_memory.py")))["PeakMemory"]

START_UTC = np.datetime64("2003-08-28T14:00:00", "ns")  # 10:00 EDT, the thesis's collection
WORKERS = 2
MITSUBA_LINES = 256  # in 4 blocks of 64 across the scan
HIT_SAMPLE_EVERY = 16  # lines traced again to count the hit sub-samples (for rays/s)


def full_context(start_utc=START_UTC, sky_bake: SkyBake | None = None) -> RenderContext:
    inst = load(config_path("sensors", "misi.toml"), Instrument)
    site = load(config_path("site", "microscene.toml"), Site)
    coll = load(config_path("collection", "hourly.toml"), CollectionConfig)
    mount = coll.mount.mount(site)
    n = inst.total_lines
    angles = coll.start_angle_deg + (np.arange(n) - inst.dark_lines_start) * inst.ifov_deg
    times = start_utc + np.round(np.arange(n) * 1e9 / inst.line_rate_hz).astype("timedelta64[ns]")
    closed = np.zeros(n, bool)
    closed[: inst.dark_lines_start] = True
    closed[n - inst.dark_lines_end:] = True
    return RenderContext(instrument=inst, site=site, mount=mount, poses=tuple(mount_pose(a, mount) for a in angles),
                         times_utc=times, shutter_closed=closed,
                         atmosphere=Atmosphere(pressure_hpa=1013.25, temperature_c=22.0, relative_humidity_pct=60.0),
                         world=SceneWorld.for_bake(load(config_path("scenes", "microscene.toml"), SceneConfig),
                                                   sky_bake),
                         sky_bake=sky_bake)


def one_hour(hour: int, cache: str) -> None:
    """Child process: render hour ``hour`` of the site whose sky cache is ``cache``; print its figures as JSON.

    Each hour is a fresh process, as ``microscene process`` gives each record: its imports are done before
    the clock starts, and what the render needs (the world, the sky cache, the kernels from numba's cache)
    is built or loaded inside the timed call, every hour."""
    ctx = full_context(START_UTC + np.timedelta64(hour, "h"), sky_bake=SkyBake(directory=cache))
    with tempfile.TemporaryDirectory() as tmp, PeakMemory() as mem:
        t = time.perf_counter()
        figures = render_to(Path(tmp), ctx, workers=WORKERS)
        wall = time.perf_counter() - t
    print(json.dumps({"wall_s": wall, "peak_gb": mem.peak / 1e9, "render_s": figures["render_s"],
                      "counts_s": figures["counts_s"]}))


def ours(hour: int, cache: Path) -> dict:
    done = subprocess.run([sys.executable, __file__, "--hour", str(hour), str(cache)], check=True,
                          capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def cached_texels(cache: Path) -> tuple[int, int, float]:
    """Texels in the site's sky cache (counted once, whichever of its packs and shards hold them), its files
    (``sim.sky_cache``: packs after an hour's ``pack_texels``, shards before) and MB."""
    packs, shards = sorted(cache.rglob("packed-*")), sorted(cache.rglob("texels-*.npz"))
    ids = [np.load(p / "ids.npy") for p in packs] + [np.load(f)["ids"] for f in shards]
    size = sum(f.stat().st_size for p in packs for f in p.iterdir()) + sum(f.stat().st_size for f in shards)
    return len(np.unique(np.concatenate(ids))) if ids else 0, len(packs) + len(shards), size / 1e6


def traced_rays(ctx: RenderContext, texels: int) -> tuple[float, float, float]:
    """Rays the first hour traces (primary + shadow + the texels' background rays; NULL-texel re-casts not
    counted), those an uncached hour would (16 background rays per hit) and the hit fraction of the primary
    rays, from every ``HIT_SAMPLE_EVERY``-th open line traced again (without the cache)."""
    plain = replace(ctx, sky_bake=None)
    scan = _scan(plain)
    open_ = np.flatnonzero(~ctx.shutter_closed)
    frac = np.mean([_trace_line(scan, plain, int(i)).hits.hit.mean() for i in open_[::HIT_SAMPLE_EVERY]])
    primary = len(open_) * ctx.instrument.pixels_per_line * ctx.oversampling ** 2
    bake = ctx.sky_bake.rays if ctx.sky_bake is not None else 0
    return primary * (1.0 + frac) + texels * bake, primary * (1.0 + frac * (1 + ctx.sky_rays)), frac


def _band_rgb(ctx: RenderContext, spectrum) -> list[float]:
    b = ctx.instrument.band_index([650.0, 550.0, 450.0])
    return [float(v) for v in (spectrum @ _scan(ctx).bands.T)[b]]


def mitsuba(ctx: RenderContext, lines: np.ndarray) -> dict:
    import mitsuba as mi
    import trimesh

    mi.set_variant("scalar_rgb")
    T = mi.ScalarTransform4f
    scan = _scan(ctx)
    scene = scan.world.tracer.scene
    inst = ctx.instrument
    mid = int(np.flatnonzero(~ctx.shutter_closed)[ctx.instrument.lines_per_scan // 2])
    from sim import atmosphere as atmos

    irr = atmos.solar_irradiance(ctx.atmosphere, float(scan.zenith_deg[mid]), scan.dayofyear)
    with tempfile.TemporaryDirectory() as tmp:
        shapes = {}
        for m, name in enumerate(scene.material_names):
            faces = scene.faces[scene.face_material == m]
            if not len(faces):
                continue
            used, inverse = np.unique(faces, return_inverse=True)
            mesh = trimesh.Trimesh(scene.vertices[used], inverse.reshape(-1, 3), process=False)
            path = Path(tmp) / f"{name}.ply"
            mesh.export(path)
            shapes[name] = {"type": "ply", "filename": str(path), "face_normals": True,
                            "bsdf": {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {
                                "type": "rgb", "value": _band_rgb(ctx, scan.world.materials.reflectance[m])}}}}
        half = inst.pixels_per_line * inst.ifov_deg / 2.0
        centre = inst.scan_angle_start_deg - half
        sensors = {}
        for k, line in enumerate(lines):
            p = ctx.poses[line]
            o = np.array([p.x_m, p.y_m, p.z_m])
            sensors[f"line{k:05d}"] = {
                "type": "perspective", "fov": 2.0 * half, "fov_axis": "y",
                "to_world": T().look_at(origin=o.tolist(), target=(o + look_direction(p.yaw_deg, centre)).tolist(),
                                        up=[0.0, 0.0, 1.0]),
                "film": {"type": "hdrfilm", "width": 1, "height": inst.pixels_per_line}}
        t = time.perf_counter()
        mscene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": ctx.sky_rays},
            "sensor": {"type": "batch", **sensors,
                       "film": {"type": "hdrfilm", "width": len(lines), "height": inst.pixels_per_line,
                                "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                       "sampler": {"type": "stratified", "sample_count": ctx.oversampling ** 2}},
            "sun": {"type": "directional", "direction": (-scan.to_sun[mid]).tolist(),
                    "irradiance": {"type": "rgb", "value": _band_rgb(ctx, irr.E_dir_normal)}},
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": _band_rgb(ctx, irr.E_diffuse / np.pi)}},
            **shapes})
        load_s = time.perf_counter() - t
        t = time.perf_counter()
        img = np.array(mi.render(mscene, spp=ctx.oversampling ** 2))
        render_s = time.perf_counter() - t
    return {"load_s": load_s, "render_s": render_s, "finite": bool(np.isfinite(img).all()),
            "mean_rgb": img.reshape(-1, 3).mean(axis=0)}


def warm_jit() -> None:
    """Compile the numba kernels into their on-disk cache (``cache=True``): a few lines of both render paths and
    one block of counts. Run in a child process, so that the parent stays bare for the memory figure."""
    ctx = full_context(sky_bake=SkyBake(directory=None))
    line = int(np.flatnonzero(~ctx.shutter_closed)[0])
    rad = render_lines(ctx, [line])["radiance"]
    render_lines(replace(ctx, sky_bake=None), [line])
    counts_lines(ctx, np.repeat(rad, 7, axis=0), line, line + 1, first_line=line - 3)  # the line and its PSF halo


def main():
    # A checkout's first render compiles the numba kernels (numba caches them beside the sources): a cost once
    # per installation, not per hour, which Mitsuba 3 paid when it was built. It is timed and printed apart.
    t = time.perf_counter()
    subprocess.run([sys.executable, __file__, "--warm-jit"], check=True)
    jit_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as site:
        cache = Path(site) / "cache"
        ctx = full_context(sky_bake=SkyBake(directory=str(cache)))
        inst = ctx.instrument
        load_before = os.getloadavg()[0]
        open_lines = int((~ctx.shutter_closed).sum())
        # Ours first, from a bare parent process (its peak memory is ours alone): the first hour of a new site
        # (its sky cache empty: the texels are cast as the hour meets them), then the next hour of the same
        # site (the sun an hour on, the same scene: the cache reused), each in a fresh process.
        ours_fig = ours(0, cache)
        texels, files, cache_mb = cached_texels(cache)
        second_fig = ours(1, cache)
        texels_after, _, _ = cached_texels(cache)
    # The site folder is gone: what follows builds its scan in this process, with nothing kept on disk.
    ctx = replace(ctx, sky_bake=replace(ctx.sky_bake, directory=None), world=replace(ctx.world, cache_dir=None))
    rays, rays_uncached, hit_frac = traced_rays(ctx, texels)
    open_ = np.flatnonzero(~ctx.shutter_closed)
    block = MITSUBA_LINES // 4
    picks = np.concatenate([open_[s: s + block] for s in np.linspace(0, len(open_) - block, 4).astype(int)])
    mit = mitsuba(ctx, picks)
    mit_s = mit["load_s"] + mit["render_s"] * open_lines / len(picks)
    wall = ours_fig["wall_s"]
    print(f"lines={inst.lines_per_scan} samples={inst.pixels_per_line} bands={inst.bands} "
          f"dark_lines={inst.dark_lines_start + inst.dark_lines_end} oversampling={ctx.oversampling} "
          f"sky_rays={ctx.sky_rays} workers={WORKERS}")
    bake = ctx.sky_bake
    print(f"sky_cache_rays_per_texel={bake.rays} sky_cache_texel_px={bake.texel_px} sky_cache_texels={texels} "
          f"sky_cache_files={files} sky_cache_mb={cache_mb:.1f} second_hour_new_texels={texels_after - texels}")
    # The machine is shared: the 1-minute load average before and after says how much of it we had.
    print(f"load_avg_before={load_before:.2f} load_avg_after={os.getloadavg()[0]:.2f} cores={os.cpu_count()}")
    print(f"jit_warmup_s={jit_s:.1f}")
    print(f"render_s={ours_fig['render_s']:.1f}")
    print(f"counts_s={ours_fig['counts_s']:.1f}")
    print(f"second_hour_render_s={second_fig['render_s']:.1f}")
    print(f"primary_hit_fraction={hit_frac:.3f}")
    print(f"rays_first_hour={rays:.3e} rays_uncached_hour={rays_uncached:.3e}")
    print(f"rays_per_s={rays / wall:.3e}")
    print(f"peak_mem_gb={ours_fig['peak_gb']:.2f}")
    print(f"mitsuba_lines_rendered={len(picks)}")
    print(f"mitsuba_load_s={mit['load_s']:.1f}")
    print(f"mitsuba_render_s={mit['render_s']:.1f}")
    print(f"mitsuba_image_finite={mit['finite']}")
    print("mitsuba_mean_rgb=" + ",".join(f"{v:.2f}" for v in mit["mean_rgb"]))
    print(f"mitsuba_s_extrapolated={mit_s:.1f}")
    print(f"full_panorama_s={wall:.1f}")
    print(f"second_hour_s={second_fig['wall_s']:.1f}")
    print(f"ratio_mitsuba_over_ours={mit_s / wall:.2f}")


if __name__ == "__main__":
    if sys.argv[1:] == ["--warm-jit"]:
        warm_jit()
    elif sys.argv[1:2] == ["--hour"]:
        one_hour(int(sys.argv[2]), sys.argv[3])
    else:
        main()
