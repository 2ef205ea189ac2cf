"""``microscene render RECORD [--workers N] [--scheduler tcp://HOST:PORT]``: the record's synthetic twin.

Reads the record (poses from ``profile.prf``, line times and shutter states
from ``lines.csv``, the atmosphere from ``met.csv``, the instrument, site and
mount from the manifest), renders chunks of lines with ``sim.render`` on N
threads of this process (Dask's threaded scheduler) or on a Dask distributed
cluster, and writes, as ENVI:

- ``sim/radiance.hdr/img`` float32 [W m-2 sr-1 um-1], before the sensor's electronics;
- ``sim/raw.hdr/img`` uint16 counts, the same shape as the measured ``raw``, dark lines included;
- truth images ``sim/material``, ``object``, ``shadow``, ``sky_view``, ``range_m`` and ``sim/truth.json``.

Each line depends only on the context and its index, so the result is the same
bit for bit whatever the number of chunks or workers. Memory is bounded by a
chunk: the outputs are memory-mapped files, which local threads write
themselves; with ``--scheduler`` the results come back to this process, which
writes them. Local threads, not processes: on this project's 2-core machines a
process per worker paid 2-3 s to start and import, built its own world and
sky cache, and ran no faster per line (the two cores slow each other by ~30 %
whatever shares them); a MicroScene hour's second render went from 18-20 s to 9.5-13 s.
Everything is written into
``sim/.partial`` first and moved into place at the end, so a failed render
leaves no half twin.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from controller.record import envi
from controller.config import config_path, load
from controller.record.products import instrument_of, mount_of, require_complete, site_of
from controller.record.records import Record, RecordError, read_record
from sim import atmosphere as atmos
from sim.dark_lines import dark_regions
from sim.pose import Pose
from sim.render import (TRUTH_IMAGES, RenderContext, SceneWorld, counts_lines, counts_window, pack_texels,
                        render_lines, render_lines_to, scene_lines)
from sim.scene.config import SceneConfig
from sim.sensor import SensorEffects, covariance_from_dark
from sim.sky_cache import SkyBake


def add_arguments(p) -> None:
    p.add_argument("record", help="the record folder")
    p.add_argument("--workers", type=int, default=None, help="local worker threads (default: the CPU count)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="a Dask distributed scheduler to use")
    p.add_argument("--chunk-lines", type=int, default=None, help="lines per task (default: about 4 tasks per worker)")
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: the collection's)")
    p.add_argument("--sky-cache", action="store_true",
                   help="background rays from the site's sky cache (runs/<site>/cache), baked once per scene")


# --- what the record says -------------------------------------------------------------------------------------

def met_means(rec: Record) -> dict:
    """Means of the weather log's rows over the collection (METRICWX), ignoring missing values."""
    out = {}
    for k in ("outTemp", "outHumidity", "pressure", "radiation"):
        vals = [r[k] for r in rec.met if r.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out


def atmosphere_of(rec: Record, site, when: dt.datetime) -> atmos.Atmosphere:
    """The atmosphere of a record: the means of its weather log over the collection."""
    m = met_means(rec)
    return atmos.atmosphere_from_weather(pressure_hpa=m["pressure"], temperature_c=m["outTemp"],
                                   humidity_pct=m["outHumidity"],
                                   radiation_wm2=m["radiation"], site=site, when=when)


def utc64(times: list[dt.datetime]) -> np.ndarray:
    return np.array([np.datetime64(t.astimezone(dt.timezone.utc).replace(tzinfo=None), "us") for t in times])


def scene_config(rec: Record) -> SceneConfig:
    start = rec.manifest.get("start", {})
    return load(Path(start.get("scene_config") or config_path("scenes", "microscene.toml")), SceneConfig)


def site_cache_dir(record: Path) -> Path:
    """The site's cache folder beside its records (``runs/<site>/cache``): what only the scene decides."""
    return Path(record).parent / "cache"


def build_context(rec: Record, *, seed: int | None = None, world=None, effects: SensorEffects | None = None,
                  sky_rays: int = 16, sky_bake: SkyBake | None = None) -> RenderContext:
    """The model's render context for a record: its poses, times, shutter, weather; the measured dark lines'
    bias (start region) and band covariance, as the thesis took them (sec. 2.2.1.1, 3.2.7)."""
    inst, site, mount = instrument_of(rec), site_of(rec), mount_of(rec)
    poses = tuple(Pose(*map(float, row[1:])) for row in rec.profile)
    times = utc64(rec.utc)
    closed = rec.shutter_closed.copy()
    open_ = np.flatnonzero(~closed)
    if not len(open_) or not closed.any():
        raise RecordError(rec.path / "lines.csv", "needs both open-shutter and dark lines to render a twin")
    atm = atmosphere_of(rec, site, rec.utc[int(open_[len(open_) // 2])])
    raw = rec.cube
    start_dark, end_dark = dark_regions(closed)
    regions = [np.asarray(raw[idx], float) for idx in (start_dark, end_dark) if len(idx) > 1]
    if not regions:
        raise RecordError(rec.path / "lines.csv", "no dark region of two lines or more: the twin's bias and noise "
                                                  "come from the dark lines")
    try:
        cov = covariance_from_dark(regions)
    except ValueError as e:
        raise RecordError(rec.path / "lines.csv", f"the dark lines cannot give the twin its noise: {e}") from None
    bias = np.asarray(raw[start_dark], float).mean(axis=(0, 1))
    if seed is None:
        seed = int(rec.manifest["start"].get("seed", 0))
    world = world or SceneWorld.for_bake(scene_config(rec), sky_bake)
    return RenderContext(instrument=inst, site=site, mount=mount, poses=poses, times_utc=times, shutter_closed=closed,
                         atmosphere=atm, world=world, seed=seed,
                         effects=effects or SensorEffects(noise_source="dark"), sky_rays=sky_rays,
                         bias_counts=bias, noise_covariance_counts2=cov, sky_bake=sky_bake)


# --- running it -----------------------------------------------------------------------------------------------

#: Lines of raw counts made in one piece (PSF, noise, quantisation).
COUNTS_BLOCK_LINES = 64


def _chunks(ctx: RenderContext, workers: int, chunk_lines: int | None) -> list[list[int]]:
    lit = np.flatnonzero(scene_lines(ctx))  # the open lines and the dark ones their PSF reaches
    # Small chunks keep both workers busy to the end and results streaming to disk (25 lines measured
    # ~30 % faster than 4 chunks a worker on the full panorama); a chunk is still worth shipping.
    n = chunk_lines or int(np.clip(np.ceil(len(lit) / (8 * max(workers, 1))), 4, 25))
    return [lit[i:i + n].tolist() for i in range(0, len(lit), n)]


def _client(scheduler: str):
    from dask.distributed import Client

    return Client(scheduler, timeout="30s")


def _create(hdr: Path, lines: int, samples: int, bands: int, dtype, **meta) -> np.ndarray:
    """An ENVI BIL file of the right size, memory-mapped for writing as (lines, samples, bands)."""
    img = hdr.with_suffix(".img")
    with open(img, "wb") as f:
        f.truncate(lines * samples * bands * np.dtype(dtype).itemsize)
    envi.write_text_atomic(hdr, envi.format_header(envi.header_meta(lines, samples, bands, dtype, **meta)))
    return envi.open_cube(hdr, mode="r+")


def _flush(a) -> None:
    while a is not None and not isinstance(a, np.memmap):
        a = a.base
    if a is not None:
        a.flush()


def _store_lines(files: dict[str, np.ndarray], idx, part: dict[str, np.ndarray]) -> None:
    files["radiance"][idx] = part["radiance"]
    for k in TRUTH_IMAGES:
        files[k][idx, :, 0] = part[k]


def _store_counts(files: dict[str, np.ndarray], lo: int, result) -> list[int]:
    """Write a block's counts; the lines of it that hold a saturated sample."""
    counts, sat = result
    files["raw"][lo:lo + len(counts)] = counts
    return (lo + np.flatnonzero(sat.any(axis=(1, 2)))).tolist()


def _distributed(client, ctx: RenderContext, chunks, blocks, files, log) -> tuple[float, list]:
    """Render the chunks and make the counts of each block on a Dask cluster; (render seconds, saturated lines).

    Results come back to this process, which writes them. The counts of a block go to the workers as soon as
    the radiance they read (the block and the PSF's halo) is in, so the electronics run while the rest still
    renders instead of serially after it."""
    from dask.distributed import as_completed

    t0 = time.perf_counter()
    missing = scene_lines(ctx).copy()  # radiance still to come (dark lines beyond the PSF's reach need none)
    pending, saturated = list(blocks), []
    shipped = client.scatter(ctx, broadcast=True)
    futures = {client.submit(render_lines, shipped, idx, pure=False): ("radiance", idx) for idx in chunks}
    queue = as_completed(futures)

    def submit_ready():
        for lo, hi in [b for b in pending if not missing[slice(*counts_window(ctx, *b))].any()]:
            pending.remove((lo, hi))
            w0, w1 = counts_window(ctx, lo, hi)
            block = client.scatter(np.array(files["radiance"][w0:w1]))  # as data, not inside the task graph
            f = client.submit(counts_lines, shipped, block, lo, hi, w0, pure=False, priority=1)
            futures[f] = ("counts", lo)
            queue.add(f)

    submit_ready()
    t_render, done = (0.0 if not chunks else None), 0
    for fut in queue:
        kind, key = futures.pop(fut)
        result = fut.result()
        if kind == "counts":
            saturated += _store_counts(files, key, result)
            continue
        _store_lines(files, key, result)
        missing[key] = False
        done += 1
        log(f"render: {done}/{len(chunks)} chunks")
        if done == len(chunks):
            t_render = time.perf_counter() - t0
        submit_ready()
    if pending:
        raise RuntimeError(f"render: counts of lines {pending[0]} never became ready")
    return t_render, saturated


def _threaded(ctx: RenderContext, chunks, blocks, files, workers: int, log) -> tuple[float, list]:
    """Render the chunks and make the counts of each block on ``workers`` threads of this process (Dask's
    threaded scheduler); (render seconds, saturated lines).

    The threads share one world and one sky cache (``sim.render`` builds them once per process) and write
    straight into the twin's memory-mapped files; the tracer's and the shading's kernels release the GIL. A
    block's counts depend on the chunks that render the radiance it reads (the block and the PSF's halo), so
    they run as soon as those are in."""
    import dask
    from dask.callbacks import Callback
    from threadpoolctl import threadpool_limits

    owner = np.full(ctx.lines, -1, np.int64)
    for c, idx in enumerate(chunks):
        owner[idx] = c

    def render(idx):
        render_lines_to(ctx, idx, lambda line, arrays: _store_lines(files, line, arrays))

    def counts(lo, hi, *_rendered):
        return _store_counts(files, lo, counts_lines(ctx, files["radiance"], lo, hi))

    graph: dict = {("radiance", c): (render, idx) for c, idx in enumerate(chunks)}
    for lo, hi in blocks:
        need = np.unique(owner[slice(*counts_window(ctx, lo, hi))])
        graph[("counts", lo)] = (counts, lo, hi, *[("radiance", int(c)) for c in need[need >= 0]])
    t0 = time.perf_counter()
    progress = {"done": 0, "t_render": 0.0 if not chunks else None}

    def posttask(key, result, dsk, state, worker_id):
        if key[0] == "radiance":
            progress["done"] += 1
            log(f"render: {progress['done']}/{len(chunks)} chunks")
            if progress["done"] == len(chunks):
                progress["t_render"] = time.perf_counter() - t0

    # One BLAS thread each: OpenBLAS's own threads spin against the render's (the second hour took 21 s instead
    # of 13 with them, measured).
    with Callback(posttask=posttask), threadpool_limits(limits=1, user_api="blas"):
        results = dask.threaded.get(graph, [("counts", lo) for lo, _ in blocks], num_workers=workers)
    return progress["t_render"], [i for lines in results for i in lines]


def render_radiance(ctx: RenderContext, workers: int = 1) -> np.ndarray:
    """The twin's radiance ``(lines, samples, bands)`` float32 alone, in memory, on ``workers`` threads: what the
    loop's renders with other draws need (no counts, no truth images, no files; zero where no scene is)."""
    from concurrent.futures import ThreadPoolExecutor

    from threadpoolctl import threadpool_limits

    inst = ctx.instrument
    out = np.zeros((ctx.lines, inst.pixels_per_line, inst.bands), np.float32)

    def store(line, arrays):
        out[line] = arrays["radiance"]

    chunks = _chunks(ctx, workers, None)
    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(max_workers=max(workers, 1)) as pool:
        list(pool.map(lambda idx: render_lines_to(ctx, idx, store), chunks))
    return out


def render_to(out: Path, ctx: RenderContext, *, workers: int = 1, scheduler: str | None = None,
              chunk_lines: int | None = None, log=None) -> dict:
    """Render ``ctx`` into the folder ``out`` (radiance, raw, truth images). Returns timing figures."""
    log = log or (lambda m: None)
    inst = ctx.instrument
    L, S, B = ctx.lines, inst.pixels_per_line, inst.bands
    out.mkdir(parents=True, exist_ok=True)
    wl = dict(wavelength_nm=inst.band_center_nm, fwhm_nm=inst.band_fwhm_nm)
    files = {"radiance": _create(out / "radiance.hdr", L, S, B, np.float32,
                                 description="microscene synthetic radiance", **wl)}
    for k, (dtype, fill) in TRUTH_IMAGES.items():
        files[k] = _create(out / f"{k}.hdr", L, S, 1, dtype, description=f"microscene truth: {k}")
        files[k][:] = fill
    files["raw"] = _create(out / "raw.hdr", L, S, B, np.uint16, description="microscene synthetic raw counts",
                           bbl=None, **wl)
    chunks = _chunks(ctx, workers, chunk_lines)
    blocks = [(lo, min(L, lo + COUNTS_BLOCK_LINES)) for lo in range(0, L, COUNTS_BLOCK_LINES)]
    t0 = time.perf_counter()
    if workers <= 1 and not scheduler:
        for done, idx in enumerate(chunks, 1):
            _store_lines(files, idx, render_lines(ctx, idx))
            log(f"render: {done}/{len(chunks)} chunks")
        t_render = time.perf_counter() - t0
        rad = files["radiance"]
        saturated = [i for lo, hi in blocks for i in _store_counts(files, lo, counts_lines(ctx, rad, lo, hi))]
    elif scheduler:
        client = _client(scheduler)
        try:
            t_render, saturated = _distributed(client, ctx, chunks, blocks, files, log)
        finally:
            client.close()
    else:
        t_render, saturated = _threaded(ctx, chunks, blocks, files, workers, log)
    t_counts = time.perf_counter() - t0 - t_render
    t_pack = time.perf_counter()
    pack_texels(ctx)  # the site cache's new texels in one table for the next hour
    t_pack = time.perf_counter() - t_pack
    for a in files.values():
        _flush(a)
    return {"render_s": t_render, "counts_s": t_counts, "pack_s": t_pack, "chunks": len(chunks),
            "saturated_lines": sorted(saturated)}


def run(record: Path, *, workers: int | None = None, scheduler: str | None = None, chunk_lines: int | None = None,
        seed: int | None = None, log=None, ctx: RenderContext | None = None, out_name: str = "sim",
        sky_cache: bool = False) -> Path:
    """Render a record's twin into ``RECORD/<out_name>/`` (atomically: a failure leaves no half folder).
    Without a ``ctx`` and with ``sky_cache``, the twin's background rays come from the site's sky cache
    (``site_cache_dir``). Off by default: the loop's re-renders of the twin, which measure its sampling error,
    do not carry the cache's site-fixed draws."""
    rec = read_record(record)
    require_complete(rec, "render its twin")
    bake = SkyBake(directory=str(site_cache_dir(rec.path))) if sky_cache else None
    ctx = ctx or build_context(rec, seed=seed, sky_bake=bake)
    if ctx.lines != rec.lines:
        raise RecordError(rec.path / "profile.prf", f"{ctx.lines} poses for {rec.lines} cube lines")
    workers = workers or os.cpu_count() or 1
    final = rec.path / out_name
    partial = rec.path / f".{out_name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    figures = render_to(partial, ctx, workers=workers, scheduler=scheduler, chunk_lines=chunk_lines, log=log)
    # The names come from the scene alone (with --scheduler this process builds no tracer).
    names = ctx.world.names()
    envi.write_text_atomic(partial / "truth.json", json.dumps({
        "materials": dict(enumerate(names["materials"])), "objects": dict(enumerate(names["objects"])),
        "seed": ctx.seed, "bbl": rec.bbl.astype(int).tolist(), **figures}, indent=1) + "\n")
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)
    return final


def main(args) -> int:
    try:
        out = run(Path(args.record), workers=args.workers, scheduler=args.scheduler, chunk_lines=args.chunk_lines,
                  seed=args.seed, log=lambda m: print(m, file=sys.stderr, flush=True), sky_cache=args.sky_cache)
    except (RecordError, envi.EnviError, ValueError) as e:
        print(f"microscene render: {e}", file=sys.stderr)
        return 1
    print(out / "raw.hdr")
    return 0
