"""A run's log as a series of standalone MCAP files (rotation), and a log whose write failures end logging
instead of the run."""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path
from typing import Any

from cell.errors import CellError, InputError
from cell.recorder.writer import Recorder
from cell.types import PickOutcome

__all__ = ["FORWARDED", "RotatingRecorder"]


class RotatingRecorder:
    """A run's log as a series of standalone MCAP files, and a log that cannot break the run.

    It has every public method and property of :class:`Recorder`: those named in ``FORWARDED`` pass to the current
    file as they are; ``log_outcome``, ``close`` and ``structlog_processor`` add rotation and failure handling.
    At the end of a cycle (after ``log_outcome``), once the current file holds ``rotate_cycles`` cycles or
    ``rotate_mb`` MB, it is closed (summary section and footer: readable on its own) and ``BASE-p0002.mcap`` ...
    is opened; names sort in the order written. Without limits it writes one ``BASE.mcap``, like
    :meth:`Recorder.open_run`.

    A write that fails (full disk, folder gone) never raises into the run: the file is closed as far as possible,
    every later call is a no-op, and ``failure`` holds the cause (the run loop ends the run with it at the end of
    the cycle). Only opening the first file raises (:class:`CellError` naming the folder and the fix).
    """

    def __init__(self, directory: Path | str, prefix: str = "run", metadata: dict[str, str] | None = None,
                 record_images: bool = True, rotate_mb: float | None = None, rotate_cycles: int | None = None,
                 **kwargs: Any) -> None:
        self._dir = Path(directory)
        self._meta = dict(metadata or {})
        self._record_images = record_images
        self._rotate_bytes = None if rotate_mb is None else int(float(rotate_mb) * 1e6)
        self._rotate_cycles = rotate_cycles
        self._kwargs = kwargs
        self._rotating = rotate_mb is not None or rotate_cycles is not None
        base = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        n = 2
        stem = base
        while any(self._dir.glob(f"{stem}.mcap")) or any(self._dir.glob(f"{stem}-p*.mcap")):
            stem = f"{base}-{n}"
            n += 1
        self._stem = stem
        self.paths: list[Path] = []
        self.failure: str | None = None
        self._cycles_in_file = 0
        self._closed = False
        self._current = self._open_next()

    def _open_next(self) -> Recorder:
        part = len(self.paths) + 1
        name = f"{self._stem}-p{part:04d}.mcap" if self._rotating else f"{self._stem}.mcap"
        meta = dict(self._meta, part=str(part))
        rec = Recorder(self._dir / name, metadata=meta, record_images=self._record_images, **self._kwargs)
        self.paths.append(rec.path)
        self._cycles_in_file = 0
        return rec

    @classmethod
    def open_run(cls, directory: Path | str, prefix: str = "run", **kwargs: Any) -> "RotatingRecorder":
        return cls(directory, prefix, **kwargs)

    # -- properties like Recorder's ----------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return self.paths[-1]

    @property
    def record_images(self) -> bool:
        return self._record_images

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_counts(self) -> dict[str, int]:
        return self._current.message_counts

    def bytes_written(self) -> int:
        """Bytes on disk over every file so far."""
        return sum(p.stat().st_size for p in self.paths if p.exists())

    def __repr__(self) -> str:
        return f"RotatingRecorder({str(self.path)!r}, files={len(self.paths)}, failure={self.failure!r})"

    # -- forwarding --------------------------------------------------------------------------------------------
    def _fail(self, err: Exception) -> None:
        self.failure = str(err)
        self._closed = True
        try:
            self._current.close()
        except Exception:  # noqa: BLE001 - the disk is already failing; the file is closed by close()'s finally
            pass
        import structlog

        # The recorder is closed, so this reaches the console only (its /log copy is skipped).
        structlog.get_logger("binpick").error("logging_stopped", reason=self.failure, mcap=str(self.path))

    def _call(self, name: str, *args: Any, **kwargs: Any) -> None:
        if self._closed:
            return
        try:
            getattr(self._current, name)(*args, **kwargs)
        except InputError as err:  # one unloggable record: skip it, keep logging
            import structlog

            structlog.get_logger("binpick").warning("log_record_skipped", call=name, reason=str(err))
        except CellError as err:
            self._fail(err)

    def structlog_processor(self, logger: Any, method_name: str, event_dict: dict[str, Any]) -> dict[str, Any]:
        if not self._closed:
            self._current.structlog_processor(logger, method_name, event_dict)
        return event_dict

    def log_outcome(self, outcome: PickOutcome, log_time_ns: int | None = None) -> None:
        self._call("log_outcome", outcome, log_time_ns)
        if self._closed:
            return
        self._cycles_in_file += 1
        full = (self._rotate_cycles is not None and self._cycles_in_file >= self._rotate_cycles) or (
            self._rotate_bytes is not None and self._current.path.stat().st_size >= self._rotate_bytes)
        if full:
            try:
                self._current.close()
                self._current = self._open_next()
            except CellError as err:
                self._fail(err)

    def close(self, summary: dict | None = None, log_time_ns: int | None = None) -> None:
        """Finish the current file with the run summary (when given). Never raises for a write failure."""
        if self._closed:
            return
        try:
            self._current.close(summary, log_time_ns)
        except CellError as err:
            self._fail(err)
        self._closed = True

    def __enter__(self) -> "RotatingRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

#: Recorder methods that RotatingRecorder passes to the current file as they are (through ``_call``: one
#: unloggable record is skipped, a failed write stops logging); each gets Recorder's signature and docstring.
FORWARDED = ("log_frame", "log_cloud", "log_plan", "log_robot", "log_tree", "log_event", "flush")


def _forward(name: str):
    target = getattr(Recorder, name)

    @functools.wraps(target)
    def method(self: RotatingRecorder, *args: Any, **kwargs: Any) -> None:
        self._call(name, *args, **kwargs)

    return method


for _name in FORWARDED:
    setattr(RotatingRecorder, _name, _forward(_name))
del _name
