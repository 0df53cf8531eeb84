"""The operator console: ``python -m cell.run ... --console``.

A live terminal view (rich ``Live``) of the running cell, redrawn from the run loop's ``tick_hooks`` (after every
tree tick, and while the loop waits between cycles or for a recovery confirmation), at most ``refresh_hz`` times
a second:

- the behaviour tree, each node's status in colour and as a symbol, the running node's feedback message;
- cycle count, picks, attempts, success rate, mean and last cycle time;
- the last grasp (score, width, height of its centre above the bin floor) and the last failure with its reason;
- robot mode and safety status, with a banner on a protective or emergency stop.

Keys (read by a small thread from the terminal in cbreak mode, or from any file descriptor in tests):

====  =====================================================================================================
p     pause at the next safe point (no new motion starts; a move in progress finishes)
r     resume
s, q  stop after the current cycle
a     abort now: the run loop stops the tree and the arm, the run ends
c     confirm recovery after a protective stop (ignored unless one is showing, so no stale confirmation
      can approve a later stop)
====  =====================================================================================================

Every key goes through :class:`cell.operator.OperatorCommands` (thread-safe); the tree reads it from the
blackboard at its safe points (:mod:`behaviours.gates`) and the run loop at cycle boundaries. The tree keeps
running in the main thread and is the only thing that commands motion; the key thread never touches a device.
"""

from __future__ import annotations

import io
import os
import select
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

from rich.console import Console, Group
from rich.file_proxy import FileProxy
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text
from rich.tree import Tree

from cell import metrics
from cell.errors import CellError
from cell.operator import OperatorView
from cell.types import OutcomeKind, SafetyStatus

__all__ = ["KEYS", "ConsoleSnapshot", "KeyReader", "OperatorConsole", "render", "run_with_console", "snapshot"]

#: key -> (what it does, shown in the help line)
KEYS: dict[str, str] = {
    "p": "pause at next safe point",
    "r": "resume",
    "s": "stop after this cycle",
    "a": "abort now",
    "c": "confirm recovery",
}

_STATUS_STYLE = {
    "SUCCESS": ("✔", "green"),
    "FAILURE": ("✘", "bold red"),
    "RUNNING": ("▶", "bold yellow"),
    "INVALID": ("·", "dim"),
}


# --------------------------------------------------------------------------------------------------------------
# What the screen shows, as data


@dataclass(frozen=True)
class NodeView:
    name: str
    status: str           # py_trees status name: SUCCESS, FAILURE, RUNNING, INVALID
    feedback: str
    depth: int


@dataclass(frozen=True)
class GraspView:
    score: float
    width_m: float
    height_m: float       # grasp centre above the bin floor


@dataclass(frozen=True)
class FailureView:
    cycle: int
    kind: str
    reason: str


@dataclass(frozen=True)
class ConsoleSnapshot:
    nodes: tuple[NodeView, ...]
    running: str                      # deepest running node ("" when the tree is idle)
    running_feedback: str
    cycle: int                        # the cycle in progress (or the next one between cycles)
    cycles_done: int
    picks: int
    attempts: int
    success_rate: float | None
    mean_cycle_s: float | None
    last_cycle_s: float | None
    last_grasp: GraspView | None
    last_failure: FailureView | None
    robot_mode: str
    safety: str
    safety_message: str
    operator: OperatorView
    held_at: str                      # the safe point a pause holds the cycle at ("" if none)
    interactive: bool
    note: str                         # the console's answer to the last key


def _nodes(root) -> tuple[NodeView, ...]:
    out: list[NodeView] = []

    def walk(node, depth: int) -> None:
        out.append(NodeView(node.name, node.status.name, str(node.feedback_message or ""), depth))
        for child in getattr(node, "children", ()) or ():
            walk(child, depth + 1)
        decorated = getattr(node, "decorated", None)
        if decorated is not None and not getattr(node, "children", None):
            walk(decorated, depth + 1)

    walk(root, 0)
    return tuple(out)


def snapshot(runner, note: str = "") -> ConsoleSnapshot:
    """Everything the console shows, read from a :class:`cell.run.CellRunner` (call it on the tree's thread)."""
    nodes = _nodes(runner.root)
    running = [n for n in nodes if n.status == "RUNNING"]
    deepest = running[-1] if running else None
    outcomes = list(runner.stats.outcomes)
    worked = [o for o in outcomes if o.kind is not OutcomeKind.BIN_EMPTY]
    picks = sum(o.kind is OutcomeKind.PICKED for o in outcomes)
    attempts = sum(o.attempts for o in outcomes)
    times = [o.timings.cycle_s for o in worked]
    floor_z = float(runner.cfg.bin.center[2])

    grasp = None
    bb = runner.bb
    try:
        current = bb.attempts or ()
    except KeyError:
        current = ()
    g = current[-1].grasp if current else next((o.grasp for o in reversed(outcomes) if o.grasp is not None), None)
    if g is not None:
        grasp = GraspView(float(g.score), float(g.width), float(g.center[2]) - floor_z)
    failure = None
    for o in reversed(outcomes):
        if o.kind is not OutcomeKind.PICKED:
            failure = FailureView(o.cycle, o.kind.value, o.reason)
            break
    try:
        st = runner.backend.arm.state()
        mode, safety, message = st.mode.value, st.safety.value, st.message
    except CellError as err:
        mode, safety, message = "unknown", "unknown", f"arm state unreadable: {err}"
    held = next((n.name for n in running if n.name.startswith("Safe point:")), "")
    return ConsoleSnapshot(
        nodes=nodes, running=deepest.name if deepest else "", running_feedback=deepest.feedback if deepest else "",
        cycle=len(outcomes) + (1 if runner.root.status.name == "RUNNING" or not outcomes else 0),
        cycles_done=len(outcomes), picks=picks, attempts=attempts,
        success_rate=metrics.success_rate(picks, attempts),
        mean_cycle_s=metrics.mean(times), last_cycle_s=times[-1] if times else None,
        last_grasp=grasp, last_failure=failure, robot_mode=mode, safety=safety, safety_message=message,
        operator=runner.operator.view(), held_at=held, interactive=bool(runner.interactive), note=note)


# --------------------------------------------------------------------------------------------------------------
# Drawing


def banner(s: ConsoleSnapshot) -> tuple[str, str] | None:
    """(text, style) of the banner line, or None."""
    if s.safety == SafetyStatus.PROTECTIVE_STOP.value:
        how = ("check the cell, then press c to confirm recovery" if s.interactive
               else "the run ends: restart with --console or --confirm-recovery")
        return f"PROTECTIVE STOP: {s.safety_message or 'the robot stopped'} - {how}", "bold white on red"
    if s.safety == SafetyStatus.EMERGENCY_STOP.value:
        return (f"EMERGENCY STOP: {s.safety_message or 'the robot stopped'} - release the stop, power the arm on "
                "and restart the run", "bold white on red")
    if s.safety not in (SafetyStatus.NORMAL.value,):
        return f"ROBOT {s.safety.upper()}: {s.safety_message}", "bold white on red"
    if s.operator.abort_requested:
        return "ABORTING: motion stopped, the run ends", "bold white on red"
    if s.operator.paused:
        where = (f"held at '{s.held_at}'" if s.held_at else
                 "between cycles" if not s.running else "holds at the next safe point")
        return f"PAUSED ({where}) - press r to resume", "bold black on yellow"
    if s.operator.stop_requested:
        return "STOP REQUESTED: the run ends after this cycle", "bold black on yellow"
    return None


def _fmt(v: float | None, unit: str = "", pct: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{v:.1%}" if pct else f"{v:.2f}{unit}"


def _subtree_end(nodes: list[NodeView], i: int) -> int:
    j = i + 1
    while j < len(nodes) and nodes[j].depth > nodes[i].depth:
        j += 1
    return j


def _running_path(nodes: list[NodeView]) -> set[int]:
    """Indices of the root, the deepest running node and every node between them."""
    path = {0} if nodes else set()
    running = [i for i, n in enumerate(nodes) if n.status == "RUNNING"]
    if not running:
        return path
    i = running[-1]  # pre-order: the last running node is the deepest of the running chain
    path.add(i)
    depth = nodes[i].depth
    for k in range(i - 1, -1, -1):
        if nodes[k].depth < depth:
            path.add(k)
            depth = nodes[k].depth
    return path


#: How far the tree is folded: 0 only branches not entered; 1 the running path with the running node's siblings;
#: 2 the running path with the running node's children.
FOLD_LEVELS = (0, 1, 2)


def fold_tree(nodes: tuple[NodeView, ...] | list[NodeView], level: int = 0) -> list[tuple[NodeView, int]]:
    """The nodes to draw at fold ``level`` and, for each, how many nodes below it are not drawn."""
    nodes = list(nodes)
    path = _running_path(nodes)
    deepest = max(path) if path else -1
    deepest_end = _subtree_end(nodes, deepest) if deepest >= 0 else -1
    parent = max((k for k in path if k < deepest and nodes[k].depth == nodes[deepest].depth - 1), default=-1)
    parent_end = _subtree_end(nodes, parent) if parent >= 0 else -1
    keep = [False] * len(nodes)
    i = 0
    while i < len(nodes):
        n = nodes[i]
        end = _subtree_end(nodes, i)
        if level == 1:
            shown = i in path or (parent < i < parent_end and n.depth == nodes[deepest].depth)
        elif level >= 2:
            shown = i in path or (deepest < i < deepest_end and n.depth == nodes[deepest].depth + 1)
        else:
            shown = True
        if not shown:
            i = end
            continue
        keep[i] = True
        folded = end > i + 1 and (
            (n.status == "INVALID" and all(m.status == "INVALID" for m in nodes[i + 1:end]))
            or (level >= 1 and i not in path))
        i = end if folded else i + 1
    hidden = [0] * len(nodes)
    kept_above: list[tuple[int, int]] = []  # (depth, index) of the kept ancestors of the node at hand
    for i, n in enumerate(nodes):
        while kept_above and kept_above[-1][0] >= n.depth:
            kept_above.pop()
        if keep[i]:
            kept_above.append((n.depth, i))
        elif kept_above:
            hidden[kept_above[-1][1]] += 1
    return [(nodes[i], hidden[i]) for i in range(len(nodes)) if keep[i]]


def _tree(nodes: list[tuple[NodeView, int]]):
    tree: Tree | None = None
    stack: list[Tree] = []
    for n, hidden in nodes:
        sym, style = _STATUS_STYLE.get(n.status, ("?", ""))
        label = Text(f"{sym} {n.name}", style=style)
        if hidden:
            label.append(f" (+{hidden})", style="dim")  # a folded branch: "· Back off (+4)"
        if n.status in ("RUNNING", "FAILURE"):
            label.append(f"  {n.status.lower()}", style=style)
        fb = n.feedback.strip()
        for word in ("running", "success", "failure"):  # py_trees' decorators start with the status: not twice
            if fb.lower().startswith(word) and n.status.lower() == word:
                fb = fb[len(word):].strip()
        if fb and n.status in ("RUNNING", "FAILURE", "SUCCESS"):
            label.append(f"  {fb}", style="italic cyan" if n.status == "RUNNING" else "dim")
        if tree is None:
            tree = Tree(label, guide_style="dim")
            stack = [tree]
            continue
        del stack[n.depth:]
        stack.append(stack[-1].add(label))
    return tree if tree is not None else Text("(no tree)")


def _stats(s: ConsoleSnapshot, compact: bool):
    g, f, op = s.last_grasp, s.last_failure, s.operator
    grasp = ("none yet" if g is None else
             f"score {g.score:.2f}, width {g.width_m * 1000:.0f} mm, height {g.height_m * 1000:.0f} mm")
    failure = "none" if f is None else f"cycle {f.cycle} {f.kind}: {f.reason}"
    safety_style = "green" if s.safety == SafetyStatus.NORMAL.value else "bold red"
    robot = Text.assemble(f"mode {s.robot_mode}, safety ", (s.safety, safety_style),
                          f"  {s.safety_message}" if s.safety_message else "")
    running = f"{s.running or '-'}" + (f": {s.running_feedback}" if s.running_feedback else "")
    flags = [name for name, on in (("paused", op.paused), ("stop requested", op.stop_requested),
                                   ("abort", op.abort_requested)) if on]
    times = f"mean {_fmt(s.mean_cycle_s, ' s')}, last {_fmt(s.last_cycle_s, ' s')}"
    if compact:  # a few lines, each cut to the width: the counters first
        rows = [
            Text.assemble(("cycle ", "bold"), f"{s.cycle} ({s.cycles_done} done)  ", ("picks ", "bold"),
                          f"{s.picks}  ", ("attempts ", "bold"), f"{s.attempts}  ", ("success rate ", "bold"),
                          _fmt(s.success_rate, pct=True)),
            Text.assemble(("cycle time ", "bold"), times, "  ", ("operator ", "bold"), ", ".join(flags) or "running"),
            Text.assemble(("robot ", "bold"), robot),
            Text.assemble(("running ", "bold"), running),
            Text.assemble(("last grasp ", "bold"), grasp),
            Text.assemble(("last failure ", "bold"), failure),
        ]
        for r in rows:
            r.no_wrap, r.overflow = True, "ellipsis"
        return Group(*rows)
    stats = Table.grid(padding=(0, 2))
    stats.add_column(style="bold")
    stats.add_column()
    stats.add_row("cycle", f"{s.cycle} ({s.cycles_done} done)")
    stats.add_row("picks", str(s.picks))
    stats.add_row("attempts", str(s.attempts))
    stats.add_row("success rate", _fmt(s.success_rate, pct=True))
    stats.add_row("cycle time", times)
    stats.add_row("last grasp", grasp)
    stats.add_row("last failure", failure)
    stats.add_row("robot", robot)
    stats.add_row("running", running)
    stats.add_row("operator", ", ".join(flags) or "running")
    return stats


def _height(console: Console, renderable, width: int) -> int:
    return len(console.render_lines(renderable, console.options.update(width=width, height=None), pad=False))


#: Narrower than this, the counters go above the tree (compact), not beside it.
SIDE_BY_SIDE_MIN_WIDTH = 110


def render(s: ConsoleSnapshot, width: int | None = None, height: int | None = None, clock: str = ""):
    """The whole screen as one rich renderable. With ``width`` and ``height`` it fits that screen: the banner and
    the counters on top always, the tree folded to the running branch when space is short (and cut, with a
    count, if even that does not fit)."""
    keys = "  ".join(f"[{k}] {v}" for k, v in KEYS.items())
    foot = Text(keys + (f"    > {s.note}" if s.note else ""), style="dim")
    if clock:
        foot = Text.assemble((clock + "  ", "dim"), foot)
    b = banner(s)
    top = [Panel(Text(b[0], style=b[1], justify="center"), style=b[1])] if b is not None else []
    if width is None or height is None:
        grid = Table.grid(expand=True, padding=(0, 1))
        grid.add_column(ratio=1)
        grid.add_column(ratio=1)
        grid.add_row(Panel(_tree(fold_tree(s.nodes, 0)), title="behaviour tree"),
                     Panel(_stats(s, compact=False), title="cell"))
        return Group(*top, grid, foot)
    measure = Console(file=io.StringIO(), width=width, height=height, color_system=None, force_terminal=False,
                      legacy_windows=False)
    foot.no_wrap, foot.overflow = True, "ellipsis"
    side = width >= SIDE_BY_SIDE_MIN_WIDTH
    fixed = sum(_height(measure, x, width) for x in top) + 1  # + the key line
    if side:
        stats_panel = Panel(_stats(s, compact=False), title="cell")
        tree_w = (width - 1) // 2
        budget = height - fixed
        floor = _height(measure, stats_panel, width - tree_w - 1)
    else:
        stats_panel = Panel(_stats(s, compact=True), title="cell")
        fixed += _height(measure, stats_panel, width)
        tree_w = width
        budget = height - fixed
        floor = 0
    tree_panel = None
    if budget < 3:  # no room for a tree panel at all: one line says so
        tree_panel = Text("(behaviour tree hidden: the terminal is too small)", style="dim", no_wrap=True,
                          overflow="ellipsis")
        budget = 10**6
    for level in FOLD_LEVELS if budget < 10**6 else ():
        candidate = Panel(_tree(fold_tree(s.nodes, level)), title="behaviour tree" + (" (folded)" if level else ""))
        if _height(measure, candidate, tree_w) <= budget:
            tree_panel = candidate
            break
    if tree_panel is None:  # even the running path does not fit: its first lines and a count
        rows = fold_tree(s.nodes, FOLD_LEVELS[-1])
        inner = max(budget - 2, 1)
        lines = measure.render_lines(_tree(rows), measure.options.update(width=tree_w - 4, height=None), pad=False)
        kept = [Text("".join(seg.text for seg in line)) for line in lines[:max(inner - 1, 0)]]
        kept.append(Text(f"… {len(lines) - len(kept)} more lines (a taller terminal shows the tree)", style="dim"))
        tree_panel = Panel(Group(*kept), title="behaviour tree (cut)", height=max(budget, 3))
    if side:
        grid = Table.grid(expand=True, padding=(0, 1))
        grid.add_column(ratio=1)
        grid.add_column(ratio=1)
        grid.add_row(tree_panel, stats_panel)
        body = [grid]
        del floor
    else:
        body = [stats_panel, tree_panel]
    return Group(*top, *body, foot)


def render_text(s: ConsoleSnapshot, width: int = 140) -> str:
    """The screen as plain text (what a test or a text capture sees)."""
    c = Console(file=io.StringIO(), width=width, color_system=None, force_terminal=False, record=True)
    c.print(render(s))
    return c.export_text()


# --------------------------------------------------------------------------------------------------------------
# Keys


class KeyReader:
    """Reads single key presses from ``fd`` on a daemon thread and hands each character to ``on_key``.

    On a terminal the fd is put into cbreak mode (no Enter needed, Ctrl-C still interrupts) and restored by
    :meth:`close`. End of input (a closed pipe) ends the thread."""

    def __init__(self, fd: int, on_key: Callable[[str], None], poll_s: float = 0.05):
        self.fd, self.on_key, self.poll_s = fd, on_key, poll_s
        self._stop = threading.Event()
        self._saved = None
        if os.isatty(fd):
            import termios
            import tty

            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        self._thread = threading.Thread(target=self._run, name="console-keys", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], self.poll_s)
                if not ready:
                    continue
                data = os.read(self.fd, 64)
            except (OSError, ValueError):
                return
            if not data:
                return
            for ch in data.decode("utf-8", errors="ignore"):
                self.on_key(ch)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None


# --------------------------------------------------------------------------------------------------------------
# The console


class _SerialisedRedirect:
    """Live's redirect of stdout or stderr, each write made under Live's own lock.

    A line printed through Live's redirect draws the view below it, rendered in the printing thread and written
    when that print ends, outside the lock Live's refresh thread draws under: two frames drawn within one refresh
    could reach the terminal in either order, and the clock on screen stepped back. Under Live's lock each frame
    is rendered and written before the next one starts."""

    def __init__(self, stream: FileProxy, lock):
        self.stream, self._lock = stream, lock

    def write(self, text: str) -> int:
        with self._lock:
            return self.stream.write(text)

    def flush(self) -> None:
        with self._lock:
            self.stream.flush()

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def _start_live(live: Live) -> None:
    """Start ``live`` with its redirects serialised (:class:`_SerialisedRedirect`)."""
    live.start()
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if isinstance(stream, FileProxy):
            setattr(sys, name, _SerialisedRedirect(stream, live._lock))


def _stop_live(live: Live) -> None:
    """Stop ``live``: its own redirects are put back first, so that Live restores the real streams."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if isinstance(stream, _SerialisedRedirect):
            setattr(sys, name, stream.stream)
    live.stop()


class _Screen:
    """The console's view at the size of the terminal it is drawn on (measured at each redraw, so a resized
    terminal is followed), with a clock so that a redraw shows the console is alive. Live's own thread draws
    it; the tree's thread only replaces ``snap`` (one attribute, no lock), so a slow terminal (a congested SSH
    link) never holds up a tick."""

    def __init__(self, snap: ConsoleSnapshot | None, t0: float) -> None:
        self.snap, self.t0 = snap, t0

    def __rich_console__(self, console: Console, options):
        clock = f"t={time.monotonic() - self.t0:6.1f} s"
        if self.snap is None:
            yield Text("binpick cell: starting the console", style="bold")
            return
        if not console.is_terminal:  # a pipe or a file has no screen to fit: the whole view
            yield render(self.snap, clock=clock)
            return
        width = options.max_width
        height = (options.height or console.height) - 1  # the cursor's line: a full screen would scroll
        yield render(self.snap, width, max(height, 6), clock=clock)


class LoadingScreen:
    """What the console shows while the cell starts (world, planner, devices): each step with its time, the
    one in progress with a spinner. Transient: it leaves no lines behind when the console takes over."""

    def __init__(self, console: Console | None = None, title: str = "binpick cell: starting") -> None:
        self.console = console if console is not None else Console()
        self.title = title
        self.done: list[tuple[str, float]] = []
        self.current = ""
        self._t = time.monotonic()
        self._live: Live | None = None

    def __rich_console__(self, console: Console, options):
        from rich.spinner import Spinner

        rows: list = [Text(self.title, style="bold")]
        rows += [Text(f"  ✔ {what}  ({dt:.1f} s)", style="green") for what, dt in self.done]
        if self.current:
            rows.append(Spinner("dots", text=Text(f" {self.current}  ({time.monotonic() - self._t:.1f} s)"),
                                style="yellow"))
        height = max((options.height or console.height) - 1, 3)
        if len(rows) > height:  # a short terminal: the title and the latest steps
            rows = rows[:1] + rows[len(rows) - height + 1:]
        yield Group(*rows)

    def start(self) -> "LoadingScreen":
        self._live = Live(self, console=self.console, auto_refresh=True, refresh_per_second=8, transient=True,
                          redirect_stdout=False, redirect_stderr=True, vertical_overflow="crop")
        _start_live(self._live)
        return self

    def step(self, what: str) -> None:
        """``what`` starts now (the previous step is done)."""
        now = time.monotonic()
        if self.current:
            self.done.append((self.current, now - self._t))
        self.current, self._t = what, now
        if self._live is not None:
            self._live.refresh()

    def stop(self) -> None:
        if self._live is not None:
            _stop_live(self._live)
            self._live = None


class OperatorConsole:
    """Draws the runner's state and turns keys into operator commands.

    ``console``: where to draw (default: the terminal). ``key_fd``: where keys come from (default: stdin when it
    is a terminal; None reads no keys). Use it as a context manager around ``runner.run()``; :meth:`hook` is
    appended to ``runner.tick_hooks`` by :meth:`start`."""

    def __init__(self, runner, console: Console | None = None, key_fd: int | None = -1,
                 refresh_hz: float = 10.0):
        self.runner = runner
        self.console = console if console is not None else Console()
        if key_fd == -1:
            key_fd = sys.stdin.fileno() if _stdin_is_tty() else None
        self.key_fd = key_fd
        self.min_dt = 1.0 / refresh_hz
        self._lock = threading.Lock()
        self._note = ""
        self._safety = SafetyStatus.NORMAL.value
        self._dirty = True
        self._last_draw = 0.0
        self._last_snap: ConsoleSnapshot | None = None
        self._live: Live | None = None
        self._keys: KeyReader | None = None
        self.draws = 0
        self._t0 = time.monotonic()
        self._screen = _Screen(None, self._t0)

    # -- keys (called on the key thread) -------------------------------------------------------------------
    def handle_key(self, key: str) -> str:
        """Act on one key; returns the note shown on screen (also for unknown keys)."""
        op = self.runner.operator
        k = key.lower()
        if k == "p":
            op.pause()
            note = "pause requested: the cell holds at the next safe point"
        elif k == "r":
            op.resume()
            note = "resumed"
        elif k in ("s", "q"):
            op.request_stop()
            note = "stop requested: the run ends after this cycle"
        elif k == "a":
            op.abort()
            note = "abort: stopping the arm now"
        elif k == "c":
            with self._lock:
                safety = self._safety
            if safety == SafetyStatus.PROTECTIVE_STOP.value:
                op.confirm_recovery()
                note = "recovery confirmed: unlocking the protective stop"
            else:
                note = "nothing to confirm (no protective stop)"
        elif k in ("\n", "\r", " "):
            return ""
        else:
            note = f"unknown key {key!r}: " + ", ".join(f"{k} {v}" for k, v in KEYS.items())
        with self._lock:
            self._note = note
            self._dirty = True
        return note

    # -- drawing (called on the tree's thread) -------------------------------------------------------------
    def snapshot(self) -> ConsoleSnapshot:
        with self._lock:
            note = self._note
        snap = snapshot(self.runner, note)
        with self._lock:
            self._safety = snap.safety
        self._last_snap = snap
        return snap

    def hook(self, runner=None) -> None:
        """A ``tick_hooks`` entry: redraw when due (or at once after a key or a safety change)."""
        now = time.monotonic()
        with self._lock:
            dirty = self._dirty
        try:
            safety = self.runner.backend.arm.state().safety.value
        except CellError:
            safety = "unknown"
        if not dirty and safety == self._safety and now - self._last_draw < self.min_dt:
            return
        self.draw()

    def draw(self) -> ConsoleSnapshot:
        snap = self.snapshot()
        with self._lock:
            self._dirty = False
        self._last_draw = time.monotonic()
        self.draws += 1
        self._screen.snap = snap  # drawn by Live's thread at its next refresh (within 1/8 s)
        return snap

    def text(self, width: int = 140) -> str:
        """The current screen as plain text (a fresh snapshot)."""
        return render_text(self.snapshot(), width)

    # -- lifecycle -----------------------------------------------------------------------------------------
    def start(self) -> "OperatorConsole":
        if self.hook not in self.runner.tick_hooks:
            self.runner.tick_hooks.append(self.hook)
        # The tick hook takes snapshots (at most refresh_hz a second, at once after a key or a safety change);
        # Live's own thread draws the latest 8 times a second, so the clock moves even while a tick blocks (the
        # first plan) and a slow terminal never blocks the tree; never taller than the terminal (cropped at the
        # bottom if ever).
        self._t0 = self._screen.t0 = time.monotonic()
        self._live = Live(self._screen, console=self.console, auto_refresh=True, refresh_per_second=8,
                          transient=False, redirect_stdout=True, redirect_stderr=True, vertical_overflow="crop")
        _start_live(self._live)
        self._relog()
        if self.key_fd is not None:
            self._keys = KeyReader(self.key_fd, self.handle_key)
        self.draw()
        return self

    def stop(self) -> None:
        if self._keys is not None:
            self._keys.close()
            self._keys = None
        if self._live is not None:
            try:
                self.draw()
            finally:
                _stop_live(self._live)
                self._live = None
                self.console.print()  # the summary that follows starts on its own line
                self._relog()
        if self.hook in self.runner.tick_hooks:
            self.runner.tick_hooks.remove(self.hook)

    def _relog(self) -> None:
        # structlog's printer holds the stderr it was configured with: point it at whatever stderr is now
        # (Live's redirect while the console runs), so log lines print above the view instead of through it.
        rec = getattr(self.runner, "recorder", None)
        from cell.logs import configure_logging

        configure_logging(self.runner.cfg.logging.level, rec if rec is not None and not rec.closed else None)

    def __enter__(self) -> "OperatorConsole":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _stdin_is_tty() -> bool:
    try:
        return os.isatty(sys.stdin.fileno())
    except (OSError, ValueError, AttributeError):
        return False


def run_with_console(runner, console: Console | None = None, key_fd: int | None = -1) -> str:
    """``runner.run()`` under the console; returns the run's stop reason."""
    con = OperatorConsole(runner, console=console, key_fd=key_fd)
    if con.key_fd is None:
        print("console: stdin is not a terminal, so keys are not read (the view still updates; a protective "
              "stop ends the run unless --confirm-recovery)", file=sys.stderr)
        runner.interactive = False  # nobody can press c
    with con:
        return runner.run()
