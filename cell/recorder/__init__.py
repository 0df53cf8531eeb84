"""MCAP recorder: one file per run, readable in Foxglove, durable at every cycle boundary.

Every message's MCAP ``log_time`` and its in-message ``timestamp`` are the wall-clock time of the call
(``log_time_ns`` argument, ``time.time_ns()`` when None), so images, annotations and transforms of one
capture share one timestamp and Foxglove synchronises them. Foxglove schemas (protobuf, the
FileDescriptorSet stored in the file) are used where one fits; our own records are JSON (message encoding
``json``, schema encoding ``jsonschema``, a real JSON Schema per topic, see ``JSON_SCHEMAS``).

=========================== ============================ =========================================================
topic                       schema                       when (messages per call)
=========================== ============================ =========================================================
/camera/depth               foxglove.RawImage            log_frame, if record_images: 1 (16UC1, mm, 0 = invalid)
/camera/color               foxglove.CompressedImage     log_frame, if record_images: 1 (jpeg)
/camera/calibration         foxglove.CameraCalibration   log_frame: 1 (K, P, size; always, even without images)
/tf                         foxglove.FrameTransform      log_frame: 1 (base->camera); log_robot: 1 (base->tcp)
/perception/bin_cloud       foxglove.PointCloud          log_cloud: 1 (x, y, z float32, frame "base"; any topic)
/perception/pga_tiles       binpick.PgaTiles (json)      log_plan: 1 (every tile: box, score, n_couples, selected)
/camera/pga_annotations     foxglove.ImageAnnotations    log_plan: 1 (tile outlines, scores, chosen contacts)
/planning/grasps            foxglove.SceneUpdate         log_plan: 1 (delete-all + one entity per grasp, "chosen")
/planning/plan              binpick.PlanRecord (json)    log_plan: 1 (timings, reason, counts, chosen grasp)
/robot/state                binpick.RobotState (json)    log_robot: 1 (joints, mode, safety, gripper)
/tree/status                binpick.TreeStatus (json)    log_tree: 1 (caller calls it when the tree changed)
/log                        foxglove.Log                 log_event: 1 (fields appended as key=value)
/cycle/summary              binpick.CycleSummary (json)  log_outcome: 1, then the file is made durable
/run/summary                binpick.RunSummary (json)    close(summary) with a summary: 1
=========================== ============================ =========================================================

The file also carries one MCAP metadata record named ``"run"`` (caller's metadata plus start time, pid,
host, record_images). Channels are registered on first use, so a topic appears once it has a message.

Durability design. The writer is chunked (zstd, CRC per chunk, message index per chunk). ``log_outcome`` and
``log_event`` at error level or above force the open chunk to be closed, compressed and written with its
message indexes, and flush Python's buffer to the OS: once ``write()`` has returned the bytes are in the
kernel's page cache, which survives SIGKILL of this process (``fsync=True`` also ``os.fsync``-s, which only
matters for power loss / kernel crash and costs milliseconds per cycle, so it is off by default). Anything
logged after the last outcome sits in memory (at most ``chunk_size`` bytes; a full chunk is written
immediately) and is what a kill loses: a killed run reads back up to its last finished cycle. Chunked +
compressed instead of unchunked records because (1) raw 16UC1 depth compresses several-fold with zstd, (2)
each chunk is CRC-checked, so a reader can tell a torn tail from data, and (3) a cycle is one or a few chunks
with indexes, so ``close()`` writes a full summary section (schemas, channels, statistics, chunk indexes) that
seekable readers (Foxglove, ``mcap`` CLI) use; a file without it still reads sequentially
(``cell.mcap_read``).

Modules: :mod:`~cell.recorder.schemas` (topics, frame names, JSON Schemas), :mod:`~cell.recorder.records` (JSON
values and records), :mod:`~cell.recorder.foxglove` (the Foxglove messages: images, transforms, annotations,
grasp markers), :mod:`~cell.recorder.writer` (:class:`Recorder`, the MCAP file and its durability) and
:mod:`~cell.recorder.rotating` (:class:`RotatingRecorder`: rotation, write failures that end logging only).
"""
from cell.recorder.foxglove import MAX_GRASP_MARKERS
from cell.recorder.rotating import RotatingRecorder
from cell.recorder.schemas import JSON_SCHEMAS, TOPICS, topic_schemas
from cell.recorder.writer import Recorder

__all__ = ["JSON_SCHEMAS", "MAX_GRASP_MARKERS", "Recorder", "RotatingRecorder", "TOPICS", "topic_schemas"]
