"""The console fits any terminal: at 80x24 and 200x50 the banner and the counters stay on top and the view is
never taller than the screen (the tree folds to the running branch); checked on the rendered text and, for a
whole sim run, in a pseudo-terminal read back with the pyte terminal emulator."""

from __future__ import annotations

import io
from dataclasses import replace

import re

import numpy as np

import pytest
from rich.console import Console

from cell.console import ConsoleSnapshot, GraspView, NodeView, fold_tree, render
from cell.operator import OperatorView


def tree_nodes() -> tuple[NodeView, ...]:
    from cell.config import load_config
    from cell.console import _nodes
    from cell.interfaces import Backend
    from behaviours.tree import build_tree, init_blackboard

    import py_trees

    py_trees.blackboard.Blackboard.clear()
    init_blackboard()
    return _nodes(build_tree(Backend(camera=None, arm=None, gripper=None), None, load_config(None)))


def with_running(nodes: tuple[NodeView, ...], name: str) -> tuple[NodeView, ...]:
    """The tree as it is while ``name`` runs: its ancestors running, everything before it done."""
    nodes = list(nodes)
    i = next(k for k, n in enumerate(nodes) if n.name == name)
    path = {i}
    d = nodes[i].depth
    for k in range(i - 1, -1, -1):
        if nodes[k].depth < d:
            path.add(k)
            d = nodes[k].depth
    out = []
    for k, n in enumerate(nodes):
        status = "RUNNING" if k in path else ("SUCCESS" if k < i else "INVALID")
        out.append(replace(n, status=status, feedback="moving" if k == i else n.feedback))
    return tuple(out)


def make_snapshot(running: str = "Approach", stop: bool = False) -> ConsoleSnapshot:
    nodes = with_running(tree_nodes(), running) if running else tree_nodes()
    op = OperatorView(paused=False, stop_requested=stop, abort_requested=False, recovery_confirmed=False, last="")
    return ConsoleSnapshot(
        nodes=nodes, running=running, running_feedback="moving" if running else "", cycle=3, cycles_done=2, picks=2, attempts=3,
        success_rate=2 / 3, mean_cycle_s=4.2, last_cycle_s=3.9, last_grasp=GraspView(0.91, 0.022, 0.054),
        last_failure=None, robot_mode="running", safety="normal", safety_message="", operator=op, held_at="",
        interactive=True, note="")


def screen(s: ConsoleSnapshot, w: int, h: int) -> list[str]:
    c = Console(file=io.StringIO(), width=w, height=h, color_system=None, record=True)
    c.print(render(s, w, h - 1, clock="t=   1.0 s"))
    return c.export_text().rstrip("\n").splitlines()


SIZES = [(80, 24), (200, 50)]
MOTIONS = ("Go home", "Pre-grasp", "Approach", "Lift", "To place bin")
#: The stop key is pressed during one of these, early in a cycle, so the rest of the cycle shows it.
EARLY_MOTIONS = ("Go home", "Pre-grasp")
RUNNING = ["Approach", "Capture", "Retreat", ""]  # deep, shallow, in the back-off branch, between cycles


@pytest.mark.parametrize("w, h", SIZES)
@pytest.mark.parametrize("running", RUNNING)
@pytest.mark.parametrize("stop", [False, True])
def test_the_view_fits_with_banner_and_counters_on_top(w, h, running, stop):
    lines = screen(make_snapshot(running, stop), w, h)
    assert len(lines) <= h - 1, "\n".join(lines)
    assert all(len(ln) <= w for ln in lines)
    top = 3 if stop else 0
    if stop:
        assert "STOP REQUESTED" in lines[1] and sum("STOP REQUESTED" in ln for ln in lines) == 1
    head = "\n".join(lines[top:top + 8])
    assert " cell " in head and "picks" in head and "success rate" in head and "66.7%" in head
    text = "\n".join(lines)
    if running:
        assert f"▶ {running}  running" in text  # the running node is always drawn
    assert "running  running" not in text and "running running" not in text
    assert lines[-1].lstrip().startswith("t=") and "[p] pause" in lines[-1]


def test_a_tall_terminal_shows_the_whole_tree_and_a_short_one_folds_it():
    nodes = tree_nodes()
    big = "\n".join(screen(make_snapshot("Approach"), 200, 50))
    for n in nodes:
        if n.name != "Back off" and not n.name.startswith(("Attempt started", "Remember failed", "Open to back",
                                                           "Retreat", "Attempt failed")):
            assert n.name in big, n.name
    assert "Back off (+5)" in big  # the branch not entered is one line
    small = "\n".join(screen(make_snapshot("Approach"), 80, 24))
    assert "(folded)" in small and "Find PGAs" not in small and "Approach" in small


def test_fold_levels():
    nodes = with_running(tree_nodes(), "Approach")
    names = lambda level: [n.name for n, _ in fold_tree(nodes, level)]  # noqa: E731
    full, off_path, path = names(0), names(1), names(2)
    assert len(full) > len(off_path) > len(path)
    assert path[:2] == ["Cell", "Pick cycle"] and path[-1] == "Approach"
    # Nothing is lost: each drawn node says how many below it are not drawn.
    for level in (0, 1, 2):
        assert sum(1 + hidden for _n, hidden in fold_tree(nodes, level)) == len(nodes)


# -- a whole sim run in a pseudo-terminal ----------------------------------------------------------------------

def run_in_pty(cols: int, rows: int, argv: list[str], stop_after_cycle_starts: bool, timeout_s: float = 240.0,
               stop_not_before_s: float = 0.0):
    """Run ``python -m cell.run ARGV`` on a pseudo-terminal of cols x rows; returns (exit code, the screens seen
    while it ran, the final screen, the scrollback, everything it wrote as text). With ``stop_after_cycle_starts``
    the operator's stop key is pressed while an early motion of a cycle runs, once the console's clock shows at least
    ``stop_not_before_s`` (so the run lasts about as long on a fast machine as on a slow one), or two clock seconds
    after that when no sampled screen showed one.

    A thread drains the terminal as fast as the run writes, as a terminal emulator does; the emulation here (pyte,
    pure Python, tens of milliseconds a frame at 200x50) runs beside it on whatever has arrived. Read and emulated
    in one loop, the run's writes waited on the emulator, and the run's frame rate was the emulator's."""
    import fcntl
    import os
    import struct
    import subprocess
    import sys
    import termios
    import threading
    import time
    from pathlib import Path

    import pyte

    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    env.update(TERM="xterm-256color", PYTHONIOENCODING="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "cell.run", *argv], stdin=slave, stdout=slave, stderr=slave,
                            cwd=Path(__file__).resolve().parents[1], env=env, start_new_session=True, close_fds=True)
    os.close(slave)
    chunks: list[tuple[float, bytes]] = []   # (when it arrived, what): appended by the drain thread only
    ended = threading.Event()

    def drain() -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:   # the run closed its end
                break
            if not data:
                break
            chunks.append((time.monotonic(), data))
        ended.set()

    reader = threading.Thread(target=drain, name="pty-drain", daemon=True)
    reader.start()
    scr = pyte.HistoryScreen(cols, rows, history=100000)
    stream = pyte.ByteStream(scr)
    screens: list[list[str]] = []
    raw = bytearray()
    sent = False
    fed = 0
    unsampled = False
    last_arrival = last_sample = 0.0
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            arrived = chunks[fed:]
            fed += len(arrived)
            for _t, data in arrived:
                raw += data
                stream.feed(data)
            if arrived:
                unsampled, last_arrival = True, arrived[-1][0]
            now = time.monotonic()
            # Look at the screen once the output pauses (a frame is whole), or every 0.5 s.
            if unsampled and (now - last_arrival >= 0.02 or now - last_sample >= 0.5):
                screens.append(list(scr.display))
                unsampled, last_sample = False, now
                # The clock from the byte stream: on a loaded machine a sampled screen can be a frame still being
                # drawn, without its bottom line.
                clock = [float(x) for x in re.findall(rb"t=\s*([\d.]+) s", bytes(raw[-20000:]))]
                # On a loaded machine a sampled screen can miss the early motions of every cycle: two clock
                # seconds later the key goes anyway, while the run still has cycles to go.
                if stop_after_cycle_starts and not sent and clock and clock[-1] >= stop_not_before_s and (any(
                        f"▶ {m}  running" in ln for ln in scr.display for m in EARLY_MOTIONS)
                        or clock[-1] >= stop_not_before_s + 2.0):
                    os.write(master, b"s")
                    sent = True
            elif not arrived:
                # The run has closed the terminal (or exited and left it open for a second): stop once all of
                # what it wrote is on the emulated screen.
                if ended.is_set() or (proc.poll() is not None and not ended.wait(1.0)):
                    if fed == len(chunks) and not unsampled:
                        break
                    continue
                time.sleep(0.01)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        reader.join(5.0)
        os.close(master)
    history = ["".join(line[x].data for x in sorted(line)) for line in scr.history.top]
    return code, screens, list(scr.display), history, raw.decode("utf-8", errors="replace")


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("cols, rows", SIZES)
def test_a_sim_run_keeps_banner_and_counters_on_screen(tmp_path, cols, rows):
    # Enough objects and cycles that the run is still going when the key is pressed on a fast machine too (a
    # cycle can take under a second of wall time; the run ends after the cycle the key falls in).
    argv = ["--backend", "sim", "--objects", "12", "--seed", "1", "--max-cycles", "20", "--console",
            "--log-dir", str(tmp_path)]
    code, screens, final, history, raw = run_in_pty(cols, rows, argv, stop_after_cycle_starts=True,
                                                    stop_not_before_s=3.0)
    everything = "\n".join(history + final)
    assert code == 0, everything
    assert "stopped by the operator" in everything
    assert "pybullet build time" not in everything
    # At start the console says what is loading instead of showing a blank screen.
    assert any("binpick cell: starting" in "\n".join(s) for s in screens)
    assert any("loading the planner" in "\n".join(s) for s in screens)
    # The console's frames: from its first draw until the run's end prints below it.
    # (A screen sampled while a frame was still arriving is left out: it has no key line at its end yet.)
    views = [s for s in screens if any("behaviour tree" in ln for ln in s) and not any("run_end" in ln for ln in s)
             and s[-1].strip() == "" and any(ln.startswith("t=") and "[p] pause" in ln for ln in s)]
    assert len(views) >= 3   # how many whole frames get sampled depends on the machine's load
    for s in views:
        text = "\n".join(s)
        # The view is whole on screen, with the banner (if any) and the counters at its top, in every frame.
        first = next(i for i, ln in enumerate(s) if ln.startswith("╭"))
        head = "\n".join(s[first:first + 10])
        assert " cell " in head and "picks" in head and "success rate" in head, text
        if "STOP REQUESTED" in text:
            assert "STOP REQUESTED" in s[first + 1] and text.count("STOP REQUESTED") == 1, text
        assert "running running" not in text and "running  running" not in text
    # The stop request is drawn (in the byte stream: on a loaded machine few sampled screens fall after it).
    assert "STOP REQUESTED: the run ends after this cycle" in raw
    # Redrawn steadily: every frame the console wrote carries its clock, which never jumps by more than a
    # couple of seconds, even while a tick blocks (read from the byte stream: screens are sampled when it pauses).
    # A log line printed from the tree's thread draws the view as well: every frame still reaches the terminal in
    # the order it was drawn, so the clock never steps back.
    clocks = [float(x) for x in re.findall(r"t=\s*([\d.]+) s", raw)]
    gaps = np.diff(clocks)
    # (The console draws 8 frames a second. Run alone beside two busy processes this read 7 a second with no gap
    # over 0.2 s; inside the whole suite on 2 cores, about 3 a second. At least 2 on average and no gap of 2 s: a
    # view redrawn only at the cycles' ends, or one whose drawing waits on the tree, shows a frame every few
    # seconds.)
    assert clocks[-1] >= 3.0 and len(clocks) > 2.0 * clocks[-1] and gaps.min() >= 0.0 and gaps.max() < 2.0, clocks
    # No stale copies of the view in the scrollback: at most the last frame, pushed up by the summary.
    assert sum("success rate" in ln and "│" in ln for ln in history) <= 1 + (cols >= 110), "\n".join(history)
