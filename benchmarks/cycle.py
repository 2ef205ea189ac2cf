"""Wall time of one full-size hour of the hourly cycle, stage by stage: collect, then the processing queue's steps.

Usage: ``python benchmarks/cycle.py [--quick] [--truth FILE] [--seed N] [--workers N] [--keep DIR]``

* collect: one emulated collection at the full MISI size (1600 open lines x 800 samples x 70 bands, the dark
  lines at both ends, 20 Hz) with the truth world of ``--truth`` (default the thesis's) behind the emulated
  spectrometer, as ``microscene demo --full`` collects it. The truth world's pre-render is the emulator's
  work, not the station's (a real spectrometer images the real site): it is timed apart
  (``truth_prerender_s``, from the launcher's call that starts the emulated clock once the world is ready) and
  left out of ``collect_s`` and of the sum. It is traced at the truth world's own 8 x 8 sub-samples per pixel
  (16 background rays each; ``--truth-subsamples`` sets fewer), on every core: at 2 x 2 its own sampling
  noise, which no floor of the twin's holds, left the quick view's error after at 1.67 x the floor (1.06 x at
  8 x 8) and a white panel fitted 2 % dark.
* the processing queue's own steps (``controller.processing.queue.step_functions``, run by
  ``controller.processing.queue.process`` as ``microscene process RECORD`` runs them): ``render`` (the twin on a Dask
  LocalCluster of ``--workers``), ``site_model``, ``calibrate``, ``validate``, ``loop``, ``learn``, each timed
  on the wall clock. ``site_model`` and ``learn`` are part of the hour too and are in the sum.

Goal: the hour's total <= 600 s on two cores (moonshot <= 360 s). ``--quick`` runs the collection config's
``[quick]`` size instead (a smoke test of the script, not the goal's size).

Prints ``name=value`` lines; the headline ``hour_total_s`` (the sum of the stages) last.
"""

from __future__ import annotations

import sys
from pathlib import Path

# This folder holds drivers.py and validation.py, which would shadow the packages: drop it from the path.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]



import argparse  # noqa: E402
import dataclasses  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
import runpy  # noqa: E402
import time  # noqa: E402

from controller.collection import collect, truth

from controller import demo

from controller.processing import queue  # noqa: E402
from controller.config import config_path  # noqa: E402
# By its file: on sys.path this folder's drivers.py and validation.py would shadow the packages.
PeakMemory = runpy.run_path(str(Path(__file__).with_name("peak_memory.py")))["PeakMemory"]

STAGES = ("collect", *queue.STEPS)


#: How long the launcher may wait for the spectrometer emulator's truth world: the full panorama's pre-render
#: (one process, the truth world's own sub-samples) runs past its default 600 s on two cores.
PRERENDER_LIMIT_S = 4 * 3600.0


_truth_source_factory = truth.truth_source_factory


def truth_factory_with(subsamples: int | None):
    def make(*a, **kw):
        factory = _truth_source_factory(*a, **kw)
        if factory is not None:
            factory.start_timeout_s = max(factory.start_timeout_s, PRERENDER_LIMIT_S)
            if subsamples is not None:
                factory.spec = dataclasses.replace(factory.spec, subsamples=subsamples)
        return factory
    return make


def timed_collection(args, run_dir: Path) -> tuple[Path, float, float]:
    """(record, wall seconds, truth pre-render seconds) of one emulated collection."""
    calls: list[float] = []
    weather_clock = collect.weather_clock

    def stamped(cfgs, offset_s):  # called when the emulated clock is set: at start, then after the pre-render
        calls.append(time.perf_counter())
        return weather_clock(cfgs, offset_s)

    ns = argparse.Namespace(run_dir=run_dir, seed=args.seed, truth=args.truth, full=not args.quick,
                            config=config_path("collection", "hourly.toml"))
    subsamples = args.truth_subsamples
    collect.weather_clock, truth.truth_source_factory = stamped, truth_factory_with(subsamples)
    try:
        t0 = time.perf_counter()
        record = demo.run_collection(ns, demo.Progress(1))
        wall = time.perf_counter() - t0
    finally:
        collect.weather_clock, truth.truth_source_factory = weather_clock, _truth_source_factory
    prerender = calls[-1] - calls[0] if len(calls) >= 2 else 0.0
    return record, wall, prerender


def timed_steps(seed: int, workers: int, log, times: dict[str, float]) -> dict:
    """The queue's step functions, each timed into ``times``."""
    def timed(name, fn):
        def run(record):
            t0 = time.perf_counter()
            try:
                return fn(record)
            finally:
                times[name] = time.perf_counter() - t0
                log(f"{name}: {times[name]:.1f} s")
        return run

    return {name: timed(name, fn) for name, fn in queue.step_functions(seed, workers, log).items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the collection config's [quick] size (a smoke test)")
    ap.add_argument("--truth", type=Path, default=None, help="truth profile (default: the thesis's)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--truth-subsamples", type=int, default=None,
                    help="the truth world's rays per pixel edge (default: its own, 8)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="render workers (default: CPU count)")
    ap.add_argument("--keep", type=Path, default=None, help="runs folder to keep the record in (default: a temp)")
    args = ap.parse_args()
    args.truth = args.truth or config_path("truth", "thesis.toml")
    log = demo.Progress(len(STAGES)).say
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.keep or Path(tmp)
        with PeakMemory() as collect_mem:
            record, wall, prerender = timed_collection(args, run_dir)
        log(f"collect: {wall:.1f} s (truth pre-render {prerender:.1f} s): {record}")
        times: dict[str, float] = {"collect": wall - prerender}
        with PeakMemory() as process_mem:
            ok = queue.process(record, seed=args.seed, workers=args.workers, log=log,
                               steps=timed_steps(args.seed, args.workers, log, times))
        if not ok:
            print(f"cycle: processing failed; see {record / queue.JOURNAL}", file=sys.stderr)
            return 1
    print(f"size={'quick' if args.quick else 'full'}")
    print(f"workers={args.workers}")
    print(f"truth_subsamples={args.truth_subsamples or 'default'}")
    print(f"truth_prerender_s={prerender:.1f}")
    for name in STAGES:
        print(f"{name}_s={times[name]:.1f}")
    # The hour's own processes: the station's collection (this process; the emulated devices and their truth
    # world, which stand in for the instrument and the site, are printed apart) and the processing (this
    # process and any workers it starts).
    print(f"collect_with_emulators_peak_rss_gb={collect_mem.peak / 1e9:.2f}")
    print(f"collect_peak_rss_gb={collect_mem.peak_self / 1e9:.2f}")
    print(f"processing_peak_rss_gb={process_mem.peak / 1e9:.2f}")
    print(f"peak_rss_gb={max(collect_mem.peak_self, process_mem.peak) / 1e9:.2f}")
    print(f"hour_total_s={sum(times[n] for n in STAGES):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
