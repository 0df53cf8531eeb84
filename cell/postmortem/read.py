"""Reading a run's MCAP file: its messages grouped into cycles, and the run's own config."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from cell.errors import CellError, InputError
from cell.mcap_read import LoggedMessage, read_log

__all__ = ["CycleLog", "RunLog", "load_run", "run_config"]


@dataclass(frozen=True, eq=False)
class CycleLog:
    """One finished cycle: its /cycle/summary record and every message written during it (file order)."""

    cycle: int
    summary: dict
    messages: tuple[LoggedMessage, ...]

    def topic(self, name: str) -> list[LoggedMessage]:
        return [m for m in self.messages if m.topic == name]

    @property
    def t_start_ns(self) -> int:
        return self.messages[0].log_time_ns

    @property
    def t_end_ns(self) -> int:
        return self.messages[-1].log_time_ns


@dataclass(frozen=True, eq=False)
class RunLog:
    path: Path
    metadata: dict[str, str]
    cycles: tuple[CycleLog, ...]
    run_summary: dict | None
    truncated: bool
    detail: str
    #: messages of a cycle that never finished (a killed run), left out of ``cycles``
    unfinished: tuple[LoggedMessage, ...] = ()
    #: messages outside any cycle (before the first one, after the last: run start/end events, the run summary)
    run_messages: tuple[LoggedMessage, ...] = field(default=())

    def cycle(self, n: int) -> CycleLog:
        for c in self.cycles:
            if c.cycle == n:
                return c
        have = f"cycles {self.cycles[0].cycle}..{self.cycles[-1].cycle}" if self.cycles else "no finished cycle"
        raise InputError(f"cycle {n} is not in {self.path.name} ({have}). Fix: pass --cycle with one of those")

    def warning(self) -> str:
        if not self.truncated:
            return ""
        last = self.cycles[-1].cycle if self.cycles else 0
        return (f"warning: {self.path.name} is truncated ({self.detail or 'no footer'}); read up to its last "
                f"complete cycle ({last}); {len(self.unfinished)} messages of an unfinished cycle left out")


def load_run(path: Path | str) -> RunLog:
    """Read ``path`` (complete or truncated) and group its messages into cycles."""
    path = Path(path)
    log = read_log(path)
    cycles: list[CycleLog] = []
    pending: list[LoggedMessage] = []
    run_msgs: list[LoggedMessage] = []
    run_summary = None
    undecoded = 0
    for m in log.messages:
        if isinstance(m.data, (bytes, bytearray)):  # the reader could not decode it (named in log.detail)
            undecoded += 1
            continue
        if m.topic == "/run/summary":
            run_summary = m.data if isinstance(m.data, dict) else None
            run_msgs.append(m)
            continue
        pending.append(m)
        if m.topic == "/cycle/summary" and isinstance(m.data, dict) and "cycle" in m.data:
            cycles.append(CycleLog(int(m.data["cycle"]), m.data, tuple(pending)))
            pending = []
    unfinished: tuple[LoggedMessage, ...] = ()
    if log.truncated:
        unfinished = tuple(pending)
    else:
        run_msgs.extend(pending)  # run_end events, the last robot states
    detail = log.detail
    if undecoded:
        print(f"warning: {path.name}: {undecoded} messages did not decode and are left out ({log.detail})",
              file=sys.stderr)
    return RunLog(path, dict(log.metadata.get("run", {})), tuple(cycles), run_summary, log.truncated, detail,
                  unfinished, tuple(run_msgs))


def run_config(run: RunLog):
    """The run's own config (metadata ``config``), or the defaults with a note when it is missing/unreadable."""
    from cell.config import CellConfig, parse_config

    raw = run.metadata.get("config")
    if raw:
        try:
            return parse_config(json.loads(raw), f"{run.path.name} metadata"), ""
        except (CellError, ValueError) as err:
            return CellConfig(), f"the run's config does not load today ({err}); using the defaults"
    return CellConfig(), "the file has no config metadata; using the defaults"
