"""The processing queue behind the scheduler, and ``microscene process RECORD``: every collection processed.

A finished collection's record is queued for its steps, in order: ``render`` (the twin), ``site_model`` (the
site model as it stands carried into the twin), ``calibrate``, ``validate``, ``loop``, then ``learn`` (the
catalog, the site model and the trends page brought up to date). Each step is idempotent: a step whose outputs
exist is not redone (``learn`` is cheap and always runs). Each step's start, end or failure goes to the
record's ``processing.jsonl`` journal; a failed step stops that record (its reason journalled) and the queue
goes on with the next. After a restart :meth:`ProcessingQueue.recover` queues again every successful record of
the runs folder whose journal does not say it is finished or failed.

The worker is one thread in the scheduler's process that runs each record in a child process
(``microscene process RECORD``), so a crash or a leak of a record's processing does not take the scheduler with
it; the render inside it distributes its lines over its own Dask ``LocalCluster`` as ``microscene render`` does,
or, with ``--scheduler tcp://HOST:PORT`` (``microscene schedule --scheduler``), over that cluster's workers, which
then fit the loop's candidates too.
An unsuccessful record is journalled ``skipped`` and only indexed in the catalog. :class:`CycleView` is what the
operator sees (the scheduler's status, the TUI's hours panel): the record being processed, those waiting, and
the catalog's latest hours.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import queue
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from controller.record.files import append_line

JOURNAL = "processing.jsonl"
#: How many of the latest hours the operator's view holds.
HOURS_SHOWN = 6
STEPS = ("render", "site_model", "calibrate", "validate", "loop", "learn")
#: The outputs whose presence says a step is done; each step writes the last of them last (validate: the metrics,
#: then the report), so a step killed part way is redone.
OUTPUTS = {"render": ("sim/raw.hdr", "sim/truth.json"), "site_model": ("sim/site_model.json",),
           "calibrate": ("calibrated.hdr", "sim/calibrated.hdr", "calibration.json"),
           "validate": ("validation/metrics.json", "validation/report.html"), "loop": ("loop/loop.json",), "learn": ()}


def add_arguments(p) -> None:
    p.add_argument("record", type=Path, help="the record folder")
    p.add_argument("--seed", type=int, default=None, help="seed of the twin and the loop (default: the record's)")
    p.add_argument("--workers", type=int, default=None, help="render worker processes (default: the CPU count)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="the Dask scheduler the render's lines and the loop's candidate fits go to "
                        "(default: threads of this process)")


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat().replace("+00:00", "Z")


def journal(record: Path, step: str, status: str, **data) -> None:
    """One line of the record's processing journal (appended and fsynced)."""
    append_line(record / JOURNAL, json.dumps({"utc": _now(), "step": step, "status": status, **data}))


def read_journal(record: Path) -> list[dict]:
    p = record / JOURNAL
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue  # a line cut by a crash
    return out


def state(record: Path) -> str:
    """``finished``, ``failed`` (the last journalled outcome), or ``pending``."""
    for e in reversed(read_journal(record)):
        if e["step"] == "record" and e["status"] in ("finished", "failed", "skipped"):
            return "failed" if e["status"] == "failed" else "finished"
    return "pending"


def done(record: Path, step: str) -> bool:
    outs = OUTPUTS[step]
    return bool(outs) and all((record / o).exists() for o in outs)


def site_dir(record: Path) -> Path:
    return record.parent


def runs_dir(record: Path) -> Path:
    return record.parent.parent


def _learn(record: Path, log) -> None:
    from controller.processing import catalog, site_model, trends

    catalog.sync(runs_dir(record))
    rows = catalog.records(runs_dir(record), site=site_dir(record).name)
    model = site_model.learn(site_dir(record), rows)
    page = trends.write(site_dir(record), rows, model)
    log(f"learn: site model holds {', '.join(e['name'] for e in model['effects']) or 'nothing yet'}; {page}")


def _index(record: Path, log) -> None:
    """An unprocessed hour still goes into the catalog (the operator's view shows its exit status)."""
    import sqlite3

    from controller.processing import catalog

    try:
        catalog.sync(runs_dir(record))
    except (catalog.CatalogError, sqlite3.Error) as e:
        log(f"process: {record}: not indexed: {e}")


def _carry(record: Path, log) -> None:
    from controller.processing import catalog, site_model

    row, _ = catalog.read_row(record)
    site_model.apply_to_twin(record, site_dir(record) / site_model.SITE_MODEL, site_model.covariates(row), log)


def step_functions(seed: int, workers: int | None, log, scheduler: str | None = None
                   ) -> dict[str, Callable[[Path], object]]:
    from controller.processing import calibrate, loop, render, validate

    return {"render": lambda r: render.run(r, workers=workers or os.cpu_count() or 1, scheduler=scheduler, seed=seed,
                                           log=None),
            "site_model": lambda r: _carry(r, log),
            "calibrate": lambda r: calibrate.run(r),
            "validate": lambda r: validate.run(r, quick=None, seed=seed, log=log),
            "loop": lambda r: loop.run(r, seed=seed, log=log, scheduler=scheduler),
            "learn": lambda r: _learn(r, log)}


def process(record: Path, *, seed: int | None = None, workers: int | None = None, scheduler: str | None = None,
            log=print, steps: dict[str, Callable[[Path], object]] | None = None) -> bool:
    """Run the record's missing steps; True when every step is done. A failure is journalled, not raised."""
    from controller.record.records import read_manifest

    record = Path(record)
    manifest = read_manifest(record)
    status = (manifest.get("stop") or {}).get("exit_status")
    if status != "success":
        journal(record, "record", "skipped", reason=f"exit status {status!r}: only successful records are processed")
        _index(record, log)
        return False
    if seed is None:
        seed = int((manifest.get("start") or {}).get("seed", 0))
    steps = steps or step_functions(seed, workers, log, scheduler)
    for name in STEPS:
        if done(record, name):
            continue
        journal(record, name, "start")
        try:
            steps[name](record)
        except Exception as e:  # noqa: BLE001 - any failure of a step is journalled and the queue goes on
            journal(record, name, "failed", reason=f"{type(e).__name__}: {e}")
            journal(record, "record", "failed", at=name, reason=f"{type(e).__name__}: {e}")
            log(f"process: {record}: {name} failed: {e}")
            return False
        journal(record, name, "done")
    journal(record, "record", "finished")
    return True


def pending(runs: Path) -> list[Path]:
    """Successful records under ``runs`` whose processing is not finished or failed, oldest first."""
    from controller.processing.catalog import record_folders
    from controller.record.records import read_manifest

    out = []
    for f in record_folders(runs):
        try:
            ok = (read_manifest(f).get("stop") or {}).get("exit_status") == "success"
        except Exception:  # noqa: BLE001 - an unreadable manifest is the catalog's and check's to report
            ok = False
        if ok and state(f) == "pending":
            out.append(f)
    return out


#: The niceness (nice(1): 0 normal, 19 the lowest) the processing child runs at. The next hour's collection
#: shares the host with it and its line timing cannot wait (a starved encoder poll or line read is a late
#: stamp or a missed line), while an hour's processing has the hour: on a small host the collection must win
#: every contended moment (``benchmarks/collection.py --beside-processing`` measures it beside one).
PROCESSING_NICE = 19


def niced(cmd: list[str], nice: int = PROCESSING_NICE) -> list[str]:
    """*cmd* run through nice(1) at niceness *nice* (inherited by its threads and children: the render's
    workers). nice(1), not ``preexec_fn=os.nice``: no Python runs in the child between fork and exec, which
    is not safe in the scheduler's threaded process. Without nice(1) (or with *nice* 0) *cmd* as it is.
    The child must stay in the scheduler's session (no ``start_new_session``): with Linux's autogroup scheduling
    (``kernel.sched_autogroup_enabled``) a new session is a group of its own, weighed equally with the
    scheduler's whatever its niceness."""
    tool = shutil.which("nice") if nice > 0 else None
    return cmd if tool is None else [tool, "-n", str(int(nice)), *cmd]


def process_command(record: Path, scheduler: str | None = None) -> list[str]:
    """``microscene process RECORD [--scheduler ...]`` in this interpreter."""
    extra = [] if scheduler is None else ["--scheduler", scheduler]
    return [sys.executable, "-m", "controller.cli", "process", str(record), *extra]


def subprocess_runner(record: Path, scheduler: str | None = None, nice: int = PROCESSING_NICE) -> int:
    """Process one record in a child process (the scheduler's worker) at niceness *nice*; ``scheduler``: its
    render's Dask scheduler."""
    return subprocess.call(niced(process_command(record, scheduler), nice), stdout=subprocess.DEVNULL)


class ProcessingQueue:
    """One worker thread taking records in order; ``runner(record)`` processes one (a child process by default)."""

    def __init__(self, runner: Callable[[Path], object] = subprocess_runner, on_event=None):
        self.runner = runner
        self._on_event = on_event or (lambda kind, **data: None)
        self._q: queue.Queue[Path | None] = queue.Queue()
        self._queued: set[Path] = set()
        self._waiting: list[Path] = []  # submitted, not started, in order
        self._running: Path | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def submit(self, record: Path) -> bool:
        record = Path(record)
        with self._lock:
            if record in self._queued:
                return False
            self._queued.add(record)
            self._waiting.append(record)
        self._on_event("processing_queued", record=str(record))
        self._q.put(record)
        return True

    def recover(self, runs: Path) -> list[Path]:
        """Queue again what a previous run left unfinished."""
        found = pending(runs) if Path(runs).is_dir() else []
        return [r for r in found if self.submit(r)]

    def status(self) -> dict:
        """What the worker is on and what waits, for the operator (JSON-able)."""
        with self._lock:
            return {"running": None if self._running is None else str(self._running),
                    "queued": [str(r) for r in self._waiting]}

    def start(self) -> None:
        self._thread = threading.Thread(target=self._work, name="processing", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None = None) -> None:
        self._q.put(None)
        if self._thread is not None:
            self._thread.join(timeout)

    def join(self) -> None:
        """Wait until everything queued so far is processed."""
        self._q.join()

    def _work(self) -> None:
        while True:
            record = self._q.get()
            try:
                if record is None:
                    return
                with self._lock:
                    self._waiting.remove(record)
                    self._running = record
                self._on_event("processing_start", record=str(record))
                try:
                    rc = self.runner(record)
                except Exception as e:  # noqa: BLE001 - the queue outlives any one record
                    rc = f"{type(e).__name__}: {e}"
                self._on_event("processing_end", record=str(record), result=str(rc))
                with self._lock:
                    self._queued.discard(record)
                    self._running = None
            finally:
                self._q.task_done()


class CycleView:
    """The queue and the catalog's latest hours as the operator sees them (``status()``, JSON-able), read on the
    controller's event loop: the catalog is read again only when its file changed, without waiting on a lock
    (a busy catalog keeps the last view, saying so)."""

    def __init__(self, work: ProcessingQueue, runs: Path, hours: int = HOURS_SHOWN):
        self.work, self.runs, self.hours = work, Path(runs), hours
        self._seen: tuple | None = None
        self._hours: list[dict] = []
        self._error: str | None = None

    def _read_hours(self) -> None:
        import sqlite3

        from controller.processing import catalog

        path = self.runs / catalog.CATALOG
        try:
            st = path.stat()
        except FileNotFoundError:
            self._seen, self._hours, self._error = None, [], None
            return
        key = (st.st_mtime_ns, st.st_size)
        if key == self._seen:
            return
        try:
            self._hours, self._error = catalog.latest(self.runs, self.hours, timeout_s=0.0), None
            self._seen = key
        except sqlite3.Error as e:
            self._error = f"catalog not read ({e})"

    def status(self) -> dict:
        self._read_hours()
        return {**self.work.status(), "hours": self._hours, "catalog_error": self._error}


def main(args) -> int:
    ok = process(args.record, seed=args.seed, workers=args.workers, scheduler=args.scheduler,
                 log=lambda m: print(m, file=sys.stderr, flush=True))
    print(args.record)
    return 0 if ok else 1
