"""``microscene tui``: the operator's terminal, a client of the running controller.

It talks to the engine only through the control socket
(:mod:`controller.collection.control_socket`), so closing or losing the terminal never
stops a scan and several terminals may watch at once. Panels: devices (state,
last reply age, fault), live weather with its staleness, scan progress (phase,
lines, dark lines, line rate, dropped lines), a quick-look of the latest lines
in one band, the schedule with the processing queue, and the event log; ``c``
swaps the quick-look and the log for the cycle's hours (the queue, and for each
latest hour its exit status, error before and after the loop, and the effects
found, from the site catalog). Keys: ``a`` abort (asks to confirm), ``p``/``u`` pause/resume,
``h``/``r`` hold/release the schedule, ``s`` skip the next run, ``n`` run now,
``c`` hours or back, ``q`` quit (the controller runs on). Laid out for 80x24.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.color import Color
from rich.style import Style
from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.css.query import NoMatches
from textual.screen import ModalScreen
from textual.widgets import Button, ContentSwitcher, Footer, Header, Label, ProgressBar, RichLog, Static

from controller.collection.control_socket import CommandError, ControlClient, default_socket_path, live_sockets

POLL_S = 0.5
QUICKLOOK_W, QUICKLOOK_H = 36, 12  # pixels; two pixel rows per text row


def _age(s) -> str:
    return "never" if s is None else f"{s:.1f} s"


def quicklook_text(ql: dict | None) -> Text:
    """Half-block rendering: each character shows two image rows (fg upper, bg lower)."""
    if not ql or not ql.get("image"):
        return Text("no lines yet", style="dim")
    img = ql["image"]
    if len(img) % 2:
        img = img + [img[-1]]
    out = Text()
    for top, bottom in zip(img[0::2], img[1::2]):
        for a, b in zip(top, bottom):
            out.append("▀", Style(color=Color.from_rgb(a, a, a), bgcolor=Color.from_rgb(b, b, b)))
        out.append("\n")
    out.append(f"{ql['band_nm']:.0f} nm  {ql['lo']:.0f}-{ql['hi']:.0f} counts", style="dim")
    return out


#: The weather panel's lines: (label, weewx name, format, units) items.
WEATHER_LINES = (
    (("T", "outTemp", "{:.1f}", "C"), ("RH", "outHumidity", "{:.0f}", "%"), ("P", "pressure", "{:.0f}", "hPa")),
    (("wind", "windSpeed", "{:.1f}", "m/s"), ("gust", "windGust", "{:.1f}", ""), ("dir", "windDir", "{:.0f}", "")),
    (("rain", "rainRate", "{:.1f}", "mm/h"), ("sun", "radiation", "{:.0f}", "W/m2")),
)


def weather_text(w: dict) -> Text:
    """The weather panel from ``status["weather"]``: ``--`` for a quantity without a reading (none yet, or
    the station could not measure it), "not reported" for one the station's register map does not report
    (``w["reported"]``; absent or None: every quantity is reported)."""
    o, reported = w["obs"] or {}, w.get("reported")
    out = Text()
    for items in WEATHER_LINES:
        shown, missing = [], []
        for label, key, fmt, units in items:
            if reported is not None and key not in reported:
                missing.append(label)
            else:
                value = "--" if o.get(key) is None else fmt.format(o[key])
                shown.append(" ".join(x for x in (label, value, units) if x))
        out.append("  ".join(shown))
        if missing:
            out.append(("  " if shown else "") + f"{', '.join(missing)} not reported", style="dim")
        out.append("\n")
    out.append(f"age {_age(w['age_s'])}", style="bold red" if w["stale"] else "green")
    if w["stale"]:
        out.append("  STALE", style="bold red reverse")
    for reason in w["tripped"]:
        out.append(f"\nSUSPEND {reason}", style="bold yellow")
    return out


def _record_name(path: str) -> str:
    return Path(path).name


def queue_text(proc: dict | None) -> str:
    """One line: what the processing worker is on and how many records wait."""
    if proc is None:
        return "queue: --"
    queued = len(proc["queued"])
    if proc["running"]:
        return f"queue: {_record_name(proc['running'])}" + (f" +{queued}" if queued else "")
    return f"queue: {queued} waiting" if queued else "queue: idle"


def hour_text(h: dict, running: str | None = None) -> Text:
    """One hour of the catalog: start, exit status, then the loop's error before > after (its floor) and on a
    second line its effects, or why there is none (processing now, failed at a step, not processed, the
    collection's reason)."""
    out = Text()
    ok = h["exit_status"] == "success"
    out.append(f"{(h['start_utc'] or '')[11:16] or '--:--'} ")
    out.append(f"{h['exit_status'] or '?':<7}", style="green" if ok else "bold yellow")
    proc = h.get("processing") or {}
    if h["rms_before"] is not None and h["rms_after"] is not None:
        out.append(f" rms {h['rms_before']:.2f} > {h['rms_after']:.2f}")
        if h.get("rms_floor") is not None:
            out.append(f" ({h['rms_floor']:.2f})", style="dim")
        out.append("\n      " + (", ".join(h["effects"]) or "no effect found"), style="cyan")
    elif running is not None and h["record"] == running:
        out.append(" processing", style="bold")
    elif proc.get("status") == "failed":
        out.append(f" failed at {proc.get('at') or proc.get('step')}", style="bold red")
    elif ok:
        out.append(" not processed yet", style="dim")
    else:
        out.append(f" {h.get('reason') or ''}", style="dim")
    return out


def cycle_text(proc: dict | None) -> Text:
    """The cycle's panel: the queue, then the latest hours (newest first), each line cut to the panel."""
    out = Text(no_wrap=True, overflow="ellipsis")
    if proc is None:
        out.append("no processing queue (one collection)", style="dim")
        return out
    out.append(queue_text(proc), style="bold")
    if proc["queued"]:
        out.append("  next " + ", ".join(_record_name(r) for r in proc["queued"][:3]), style="dim")
    for h in proc["hours"]:
        out.append("\n")
        out.append_text(hour_text(h, proc["running"]))
    if not proc["hours"]:
        out.append("\nno hours in the catalog yet", style="dim")
    if proc.get("catalog_error"):
        out.append(f"\n{proc['catalog_error']}", style="yellow")
    return out


class ConfirmAbort(ModalScreen[bool]):
    BINDINGS = [("y", "answer(True)", "Abort"), ("n,escape", "answer(False)", "Keep scanning")]
    DEFAULT_CSS = """
    ConfirmAbort { align: center middle; }
    #dialog { width: 50; height: 9; border: thick $error; background: $surface; padding: 0 1; }
    #dialog Horizontal { height: 3; align: center middle; }
    """

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog"):
            yield Label("Abort the running collection?\nThe hour is recorded as aborted.")
            with Horizontal():
                yield Button("Abort (y)", variant="error", id="yes")
                yield Button("Keep (n)", variant="primary", id="no")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "yes")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class OperatorApp(App):
    TITLE = "microscene"
    CSS = """
    Screen { layout: vertical; }
    #main { height: 1fr; }
    #left, #right { width: 1fr; }
    .panel { border: round $primary; padding: 0 1; height: auto; }
    #devices { height: 6; } #weather { height: 7; } #schedule { height: 1fr; }
    #scan { height: 6; } #quicklook { height: 8; } #bottom, #live { height: 1fr; }
    #events, #hours { height: 1fr; border: round $primary; }
    #hours { text-wrap: nowrap; text-overflow: ellipsis; }
    ProgressBar { height: 1; }
    """
    BINDINGS = [
        Binding("a", "abort", "Abort"), Binding("p", "cmd('pause')", "Pause"), Binding("u", "cmd('resume')", "Resume"),
        Binding("h", "cmd('hold')", "Hold"), Binding("r", "cmd('release')", "Release"),
        Binding("s", "cmd('skip_next')", "Skip"), Binding("n", "cmd('run_now')", "Run now"),
        Binding("c", "toggle_hours", "Hours"), Binding("q", "quit", "Quit"),
    ]

    def __init__(self, socket_path: Path | str):
        super().__init__()
        self.client = ControlClient(socket_path)
        self.socket_path = Path(socket_path)
        self.status: dict | None = None
        self.events_seq = 0

    def compose(self) -> ComposeResult:
        yield Header()
        with Horizontal(id="main"):
            with Vertical(id="left"):
                yield Static(id="devices", classes="panel")
                yield Static(id="weather", classes="panel")
                yield Static(id="schedule", classes="panel")
            with Vertical(id="right"):
                with Vertical(id="scan", classes="panel"):
                    yield Static(id="scan_text")
                    yield ProgressBar(id="progress", total=1, show_eta=False)
                with ContentSwitcher(id="bottom", initial="live"):
                    with Vertical(id="live"):
                        yield Static(id="quicklook", classes="panel")
                        yield RichLog(id="events", max_lines=200, wrap=False, markup=False)
                    yield Static(id="hours", classes="panel")
        yield Footer()

    def on_mount(self) -> None:
        for pid, title in (("devices", "devices"), ("weather", "weather"), ("schedule", "schedule"),
                           ("scan", "scan"), ("quicklook", "quick-look"), ("events", "events"),
                           ("hours", "hours, newest first (c: back)")):
            self.query_one(f"#{pid}").border_title = title
        self.sub_title = str(self.socket_path)
        self.set_interval(POLL_S, self.poll)
        self.call_later(self.poll)

    async def poll(self) -> None:
        try:
            status = await self.client.request("status")
            ql = await self.client.request("quicklook", width=QUICKLOOK_W, height=QUICKLOOK_H)
            events = await self.client.request("events", since=self.events_seq)
        except (OSError, CommandError) as e:
            self.sub_title = f"not connected to {self.socket_path}: {e}"
            return
        if not self.default_screen.is_attached:
            return  # the app closed while the requests were out: nothing left to draw on
        try:
            log = self.query_one("#events", RichLog)
        except NoMatches:
            return  # closing: the screen is still attached while its widgets are being removed (CI saw it)
        # ``status`` and the panels change together (no await between), so what the app holds is what it shows.
        self.status = status
        self.sub_title = str(self.socket_path)
        for ev in events:
            self.events_seq = max(self.events_seq, ev["seq"])
            # An event that carries its own sentence (``message``) is shown as that sentence.
            data = ev.get("message") or " ".join(f"{k}={v}" for k, v in ev.items() if k not in ("seq", "time", "kind"))
            log.write(f"{ev['time'][11:19]} {ev['kind']} {data}")
        self.render_status(self.status, ql)

    def render_status(self, st: dict, ql: dict | None) -> None:
        dev = "\n".join(f"{n:<12} {d['state']:<7} {_age(d['age_s']):>8}"
                        + (f"\n  {d['error'][:34]}" if d["error"] else "") for n, d in st["devices"].items())
        self.query_one("#devices", Static).update(dev)
        self.query_one("#weather", Static).update(weather_text(st["weather"]))
        sc = st["schedule"]
        if sc is None:
            sched = Text("one collection (no schedule)", style="dim")
        else:
            nxt = sc.get("next_run")
            sched = Text(f"next {nxt[11:16]} UTC\n" if nxt else "no daylight hour ahead\n")
            sched.append("HELD" if sc["held"] else "active", style="bold yellow" if sc["held"] else "green")
            sched.append("  skip-next" if sc["skip_next"] else "")
            sched.append(f"\nrunning: {sc['running']}" if sc["running"] else "\nidle")
        last = st.get("last_outcome")
        if last:
            sched.append(f"\nlast: {last['exit_status']} {str(last['reason'])[:30]}")
        proc = None if sc is None else sc.get("processing")
        if proc is not None:
            sched.append("\n" + queue_text(proc))
        self.query_one("#schedule", Static).update(sched)
        self.query_one("#hours", Static).update(cycle_text(proc))
        e, s = st["engine"], st["scan"]
        exp = s["expected"]
        total = exp["dark_lines_start"] + exp["lines_per_scan"] + exp["dark_lines_end"]
        lines = s.get("lines", 0)
        rate = s.get("line_rate_hz")
        scan = Text(f"{e['state']}  {e['phase'] or '-'}" + (f"  ({e['suspended_by']})" if e["suspended_by"] else ""),
                    style="bold")
        scan.append(f"\nlines {lines}/{total}  dark {s.get('dark_lines_start', 0)}+{s.get('dark_lines_end', 0)}"
                    f"\nrate {'--' if rate is None else f'{rate:.1f}'} Hz  dropped {s.get('dropped', 0)}")
        self.query_one("#scan_text", Static).update(scan)
        self.query_one("#progress", ProgressBar).update(total=total, progress=min(lines, total))
        self.query_one("#quicklook", Static).update(quicklook_text(ql))

    async def _send(self, cmd: str, **args) -> None:
        try:
            reply = await self.client.request(cmd, **args)
        except (OSError, CommandError) as e:
            self.notify(f"{cmd}: {e}", severity="error")
            return
        self.notify(f"{cmd}: {reply}")

    def action_toggle_hours(self) -> None:
        switcher = self.query_one("#bottom", ContentSwitcher)
        switcher.current = "hours" if switcher.current == "live" else "live"

    async def action_cmd(self, cmd: str) -> None:
        await self._send(cmd)

    def action_abort(self) -> None:
        async def answered(yes: bool | None) -> None:
            if yes:
                await self._send("abort", confirm=True, reason="operator abort from the TUI")
            else:
                self.notify("abort cancelled: the scan goes on")

        self.push_screen(ConfirmAbort(), answered)

    async def on_unmount(self) -> None:
        await self.client.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", type=Path, default=None,
                   help=f"the controller's control socket (default: the one live controller in "
                        f"{default_socket_path().parent}, else {default_socket_path().name}, waiting for it)")


def main(args) -> int:
    if args.socket is not None:
        path = args.socket
    else:
        live = live_sockets()
        if len(live) > 1:
            print("microscene tui: several controllers are running; pick one with --socket:", file=sys.stderr)
            for p in live:
                print(f"  {p}", file=sys.stderr)
            return 2
        # None live: the station's socket, which the TUI keeps trying until its controller starts.
        path = live[0] if live else default_socket_path()
    OperatorApp(path).run()
    return 0
