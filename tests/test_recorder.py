"""MCAP recorder and reader: round trips through the file's own schemas, durability at cycle boundaries."""

from __future__ import annotations

import io
import json
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.Log_pb2 import Log as InstalledLog
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage as InstalledRawImage
from scipy.spatial.transform import Rotation

from cell.errors import CellError, InputError
from cell.mcap_read import LoggedMessage, read_log, read_messages, topic_counts
from cell.recorder import Recorder
from cell.types import (
    CameraIntrinsics,
    CycleTimings,
    Grasp,
    GripperState,
    OutcomeKind,
    PGATile,
    PickOutcome,
    PlanResult,
    PlanTimings,
    RGBDFrame,
    RobotMode,
    RobotState,
    SafetyStatus,
)

H, W = 48, 64
T0 = 1_700_000_000_000_000_000


def make_frame(h: int = H, w: int = W, seed: int = 0, frame_id: int = 0) -> RGBDFrame:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 1.5, (h, w)).astype(np.float32)
    depth[0, :5] = 0.0  # no return
    depth[1, 0] = np.nan  # bad pixel
    color = np.zeros((h, w, 3), dtype=np.uint8)
    color[: h // 2, :, 0] = 230  # top half red, bottom half blue (RGB)
    color[h // 2 :, :, 2] = 230
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [170, 5, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.61, -0.12, 1.35]
    intrinsics = CameraIntrinsics(w, h, 60.0, 61.0, w / 2, h / 2)
    return RGBDFrame(color, depth, intrinsics, T, stamp_s=12.5, frame_id=frame_id)


def make_grasp(x: float, score: float, tile: int = 0) -> Grasp:
    approach = np.array([0.0, 0.0, -1.0])
    baseline = np.array([np.cos(x), np.sin(x), 0.0])
    return Grasp(np.array([0.5 + x, -0.1, 0.08]), 0.035 + x / 10, approach, baseline, score=score, tile_index=tile)


def make_plan() -> tuple[PlanResult, Grasp]:
    tiles = tuple(
        PGATile(i, (i // 4) * 12, (i % 4) * 16, (i // 4) * 12 + 12, (i % 4) * 16 + 16, score=s, n_couples=n)
        for i, (s, n) in enumerate([(0.9, 7), (0.2, 1), (0.0, 0), (0.6, 4), (0.75, 5), (0.1, 1)])
    )
    grasps = (make_grasp(0.02, 0.95, 0), make_grasp(0.04, 0.8, 3), make_grasp(0.06, 0.7, 4))
    plan = PlanResult(
        grasps=grasps,
        tiles=tiles,
        selected_tiles=(0, 4),
        candidates=grasps + (make_grasp(0.1, 0.3),),
        timings=PlanTimings(cloud_s=0.01, pga_s=0.02, contacts_s=0.03, grasps_s=0.04),
        reason="",
        bin_empty=False,
    )
    return plan, grasps[0]


def robot_state() -> RobotState:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    T[:3, 3] = [0.4, 0.2, 0.3]
    return RobotState(np.linspace(-1, 1, 6), T, RobotMode.RUNNING, SafetyStatus.PROTECTIVE_STOP, "stopped")


def outcome(cycle: int, grasp: Grasp | None) -> PickOutcome:
    return PickOutcome(
        cycle=cycle,
        kind=OutcomeKind.PICKED if grasp is not None else OutcomeKind.NO_GRASP,
        reason=f"cycle {cycle} done",
        attempts=1 if grasp is not None else 0,
        grasp=grasp,
        collision=False if grasp is not None else None,
        timings=CycleTimings(
            capture_s=0.1, plan=PlanTimings(0.01, 0.02, 0.03, 0.04), motion_s=2.5, cycle_s=3.0, sim_s=2.9
        ),
    )


def write_run(path: Path, record_images: bool = True) -> dict:
    """The reference run: 2 cycles; returns what the test expects per topic and the objects written."""
    frame = make_frame()
    plan, chosen = make_plan()
    cloud = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    cloud[7] = np.nan  # dropped by log_cloud
    state = robot_state()
    gripper = GripperState(width=0.042, object_detected=True, busy=False, force=20.0)
    t = T0
    with Recorder(path, metadata={"scene": "seed-7"}, record_images=record_images) as rec:
        for cycle in (1, 2):
            rec.log_frame(frame, cycle, t)
            rec.log_cloud(cloud, cycle, t + 1)
            rec.log_plan(plan, cycle, chosen if cycle == 1 else None, frame=frame, log_time_ns=t + 2)
            rec.log_robot(state, gripper, t + 3)
            rec.log_robot(state, None, t + 4)
            rec.log_tree([("root", "RUNNING", ""), ("pick", "SUCCESS", "grasped")], t + 5)
            rec.log_event("warning", "slow plan", t + 6, cycle=cycle, note="took a while")
            rec.log_outcome(outcome(cycle, chosen if cycle == 1 else None), t + 7)
            t += 1_000_000_000
        rec.close(summary={"cycles": 2, "picked": np.int64(1), "rate": np.float32(0.5), "worst": float("nan")})
    counts = {
        "/camera/calibration": 2,
        "/tf": 2 + 4,
        "/perception/bin_cloud": 2,
        "/perception/pga_tiles": 2,
        "/camera/pga_annotations": 2,
        "/planning/grasps": 2,
        "/planning/plan": 2,
        "/robot/state": 4,
        "/tree/status": 2,
        "/log": 2,
        "/cycle/summary": 2,
        "/run/summary": 1,
    }
    if record_images:
        counts.update({"/camera/depth": 2, "/camera/color": 2})
    return {"counts": counts, "frame": frame, "plan": plan, "chosen": chosen, "cloud": cloud, "state": state}


def by_topic(messages: list[LoggedMessage], topic: str) -> list[LoggedMessage]:
    return [m for m in messages if m.topic == topic]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    written = write_run(path)
    return path, written, read_log(path)


# ------------------------------------------------------------------------------------------------------------


def test_complete_file_reads_clean_with_expected_counts(run):
    path, written, log = run
    assert not log.truncated and log.summary_present and log.detail == ""
    assert topic_counts(log.messages) == written["counts"]
    assert log.metadata["run"]["scene"] == "seed-7" and log.metadata["run"]["record_images"] == "true"
    assert [m.topic for m in read_messages(path)] == [m.topic for m in log.messages]
    times = [m.log_time_ns for m in log.messages]
    assert times == sorted(times) and times[0] == T0


def assert_decodes_with_stored_schemas(path, log) -> None:
    """Every message of a complete file decoded with the schemas stored in it: Foxglove protobuf classes built
    from the file's descriptors, our JSON records valid against the file's JSON Schemas. Also used on a sim
    run's file (tests/test_postmortem.py)."""
    from mcap.reader import make_reader  # the seekable reader: needs the summary section close() wrote

    assert log.detail == "", log.detail  # the reader names any message it could not decode
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    stored = {s.name: s for s in summary.schemas.values()}
    assert sum(summary.statistics.channel_message_counts.values()) == len(log.messages)
    import jsonschema

    for m in log.messages:
        schema = stored[m.schema_name]
        if m.encoding == "protobuf":
            assert schema.encoding == "protobuf"
            assert m.data.DESCRIPTOR.full_name == m.schema_name
            assert m.schema_name.startswith("foxglove.")
        else:
            assert (m.encoding, schema.encoding) == ("json", "jsonschema")
            assert m.schema_name.startswith("binpick.")
            jsonschema.validate(m.data, json.loads(schema.data))


def test_every_message_decodes_with_the_schemas_stored_in_the_file(run):
    path, _, log = run
    assert_decodes_with_stored_schemas(path, log)
    depth = by_topic(log.messages, "/camera/depth")[0].data
    # decoded with classes built from the file's FileDescriptorSet, not the installed package
    assert type(depth) is not InstalledRawImage and not isinstance(depth, InstalledRawImage)


def test_depth_round_trips_to_the_millimetre_as_16uc1(run):
    _, written, log = run
    frame = written["frame"]
    img = by_topic(log.messages, "/camera/depth")[0].data
    assert (img.encoding, img.width, img.height, img.step, img.frame_id) == ("16UC1", W, H, 2 * W, "camera")
    mm = np.frombuffer(img.data, dtype="<u2").reshape(H, W)
    src = np.asarray(frame.depth, dtype=np.float64)
    valid = np.isfinite(src) & (src > 0)
    assert np.all(np.abs(mm[valid] / 1000.0 - src[valid]) <= 0.0005 + 1e-9)
    assert np.all(mm[~valid] == 0) and (~valid).sum() == 6
    color = by_topic(log.messages, "/camera/color")[0].data
    assert color.format == "jpeg" and color.data[:2] == b"\xff\xd8" and color.frame_id == "camera"
    import cv2

    decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(color.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert decoded.shape == (H, W, 3)
    assert np.mean(np.abs(decoded.astype(int) - frame.color.astype(int))) < 8
    assert decoded[: H // 2 - 4, :, 0].min() > 180 and decoded[: H // 2 - 4, :, 2].max() < 60  # RGB order kept
    cal = by_topic(log.messages, "/camera/calibration")[0].data
    assert np.allclose(np.reshape(cal.K, (3, 3)), frame.intrinsics.K)
    assert np.allclose(np.reshape(cal.P, (3, 4))[:, :3], frame.intrinsics.K) and (cal.width, cal.height) == (W, H)


def _T_of(tf) -> np.ndarray:
    T = np.eye(4)
    q = tf.rotation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


def test_transforms_round_trip(run):
    _, written, log = run
    tfs = [m.data for m in by_topic(log.messages, "/tf")]
    cams = [tf for tf in tfs if (tf.parent_frame_id, tf.child_frame_id) == ("base", "camera")]
    tcps = [tf for tf in tfs if (tf.parent_frame_id, tf.child_frame_id) == ("base", "tcp")]
    assert len(cams) == 2 and len(tcps) == 4
    assert np.allclose(_T_of(cams[0]), written["frame"].T_base_camera, atol=1e-9)
    assert np.allclose(_T_of(tcps[0]), written["state"].T_base_tcp, atol=1e-9)
    assert cams[1].timestamp.ToNanoseconds() == T0 + 1_000_000_000


def test_cloud_round_trips_without_non_finite_rows(run):
    _, written, log = run
    pc = by_topic(log.messages, "/perception/bin_cloud")[0].data
    assert pc.frame_id == "base" and pc.point_stride == 12
    assert [(f.name, f.offset) for f in pc.fields] == [("x", 0), ("y", 4), ("z", 8)]
    pts = np.frombuffer(pc.data, dtype="<f4").reshape(-1, 3)
    expected = written["cloud"][np.all(np.isfinite(written["cloud"]), axis=1)]
    assert np.array_equal(pts, expected) and len(pts) == 49


def test_json_records_round_trip(run):
    _, written, log = run
    plan, chosen = written["plan"], written["chosen"]
    summaries = [m.data for m in by_topic(log.messages, "/cycle/summary")]
    assert [s["cycle"] for s in summaries] == [1, 2]
    s1, s2 = summaries
    assert (s1["kind"], s1["reason"], s1["attempts"], s1["collision"]) == ("picked", "cycle 1 done", 1, False)
    assert (s2["kind"], s2["grasp"], s2["collision"]) == ("no_grasp", None, None)
    assert np.allclose(s1["grasp"]["contact"], chosen.contact) and s1["grasp"]["width"] == chosen.width
    assert np.allclose(s1["grasp"]["baseline"], chosen.baseline) and s1["grasp"]["tile_index"] == 0
    assert s1["timings"]["cycle_s"] == 3.0 and s1["timings"]["plan"]["total_s"] == pytest.approx(0.1)
    plans = [m.data for m in by_topic(log.messages, "/planning/plan")]
    counts = {"tiles": 6, "pga_tiles": 3, "selected_tiles": 2, "candidates": 4, "grasps": 3, "markers": 3}
    assert plans[0]["counts"] == counts
    assert plans[0]["timings"]["pga_s"] == 0.02 and plans[0]["selected_tiles"] == [0, 4]
    assert np.allclose(plans[0]["chosen"]["approach"], chosen.approach) and plans[1]["chosen"] is None
    tiles = by_topic(log.messages, "/perception/pga_tiles")[0].data["tiles"]
    assert [(t["index"], t["selected"], t["n_couples"]) for t in tiles][:2] == [(0, True, 7), (1, False, 1)]
    assert [t["score"] for t in tiles] == [t.score for t in plan.tiles]
    robot = [m.data for m in by_topic(log.messages, "/robot/state")]
    assert np.allclose(robot[0]["joints"], np.linspace(-1, 1, 6))
    assert (robot[0]["safety"], robot[0]["faulted"], robot[0]["message"]) == ("protective_stop", True, "stopped")
    assert robot[0]["gripper"] == {"width": 0.042, "object_detected": True, "busy": False, "force": 20.0}
    assert robot[1]["gripper"] is None
    trees = [m.data for m in by_topic(log.messages, "/tree/status")]
    assert [t["tick"] for t in trees] == [1, 2]
    assert trees[0]["nodes"][1] == {"name": "pick", "status": "SUCCESS", "feedback": "grasped"}
    run_summary = by_topic(log.messages, "/run/summary")[0].data
    assert run_summary == {"cycles": 2, "picked": 1, "rate": 0.5, "worst": None}


def test_log_event_levels_and_fields(run):
    _, _, log = run
    entry = by_topic(log.messages, "/log")[0].data
    assert entry.level == InstalledLog.Level.WARNING
    assert entry.message == 'slow plan cycle=1 note="took a while"'


def test_grasp_markers_and_tile_annotations(run):
    _, written, log = run
    chosen = written["chosen"]
    scene = by_topic(log.messages, "/planning/grasps")[0].data
    ids = [e.id for e in scene.entities]
    assert ids == ["grasp-000", "grasp-001", "chosen"]  # ranked grasp 0 is the chosen one: drawn once, as "chosen"
    assert len(scene.deletions) == 1  # previous cycle's markers are cleared
    by_id = {e.id: e for e in scene.entities}
    assert all(e.frame_id == "base" and len(e.cubes) == 3 and len(e.lines) == 1 for e in scene.entities)
    assert (by_id["chosen"].cubes[0].color.g, by_id["chosen"].cubes[0].color.a) != (
        by_id["grasp-000"].cubes[0].color.g,
        by_id["grasp-000"].cubes[0].color.a,
    )
    fingers = np.array([[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in by_id["chosen"].cubes[:2]])
    mid = fingers.mean(axis=0)
    across = fingers[1] - fingers[0]
    assert np.allclose(across / np.linalg.norm(across), chosen.baseline, atol=1e-9)  # fingers along the baseline
    assert np.linalg.norm(across) > chosen.width
    assert np.dot(mid - chosen.center, chosen.approach) < 0  # the gripper body is on the approach side
    assert [e.id for e in by_topic(log.messages, "/planning/grasps")[1].data.entities] == [
        "grasp-000",
        "grasp-001",
        "grasp-002",
    ]
    ann = by_topic(log.messages, "/camera/pga_annotations")[0].data
    loops = [p for p in ann.points if p.type == 2]  # LINE_LOOP
    assert len(loops) == 6 and all(len(p.points) == 4 for p in loops)
    assert loops[0].thickness > loops[1].thickness and loops[4].thickness == loops[0].thickness
    assert (loops[0].points[2].x, loops[0].points[2].y) == (16, 12)
    assert sorted(t.text for t in ann.texts) == sorted(["0.90", "0.20", "0.60", "0.75", "0.10"])
    image_time = by_topic(log.messages, "/camera/depth")[0].data.timestamp.ToNanoseconds()
    assert ann.points[0].timestamp.ToNanoseconds() == image_time  # overlays the image it was computed on
    assert len(ann.points) == 6 + 2  # the chosen contacts, projected


def test_without_images_only_calibration_and_tf_from_frames(tmp_path):
    path = tmp_path / "noimg.mcap"
    written = write_run(path, record_images=False)
    log = read_log(path)
    assert topic_counts(log.messages) == written["counts"]
    assert "/camera/depth" not in topic_counts(log.messages)


def test_file_is_small_for_a_vga_frame(tmp_path):
    h, w = 480, 640
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (0.9 + 0.0002 * xx + 0.0001 * yy).astype(np.float32)
    color = np.stack([xx % 256, yy % 256, np.full_like(xx, 90)], axis=-1).astype(np.uint8)
    frame = RGBDFrame(color, depth, CameraIntrinsics(w, h, 600, 600, 320, 240), np.eye(4), 0.0)
    with Recorder(tmp_path / "vga.mcap") as rec:
        rec.log_frame(frame, 1)
        rec.log_outcome(outcome(1, None))
    size = (tmp_path / "vga.mcap").stat().st_size
    assert size < h * w * 2 / 4  # compressed: well under the raw z16 depth alone
    img = by_topic(read_messages(tmp_path / "vga.mcap"), "/camera/depth")[0].data
    assert len(img.data) == h * w * 2


# -- durability ----------------------------------------------------------------------------------------------

_KILLED_RUN = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {tests!r})
    from test_recorder import make_frame, make_plan, outcome, robot_state
    from cell.recorder import Recorder
    rec = Recorder({path!r})
    plan, chosen = make_plan()
    for cycle in (1, 2, 3):
        rec.log_frame(make_frame(), cycle)
        rec.log_plan(plan, cycle, chosen)
        rec.log_robot(robot_state(), None)
        if cycle == 3:
            os.kill(os.getpid(), signal.SIGKILL)
        rec.log_outcome(outcome(cycle, chosen))
    rec.close()
    """
)


def test_sigkill_after_cycle_two_leaves_cycles_one_and_two(tmp_path):
    path = tmp_path / "killed.mcap"
    script = _KILLED_RUN.format(tests=str(Path(__file__).parent), path=str(path))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    log = read_log(path)
    assert log.truncated and not log.summary_present and "footer" in log.detail
    assert [m.data["cycle"] for m in by_topic(log.messages, "/cycle/summary")] == [1, 2]
    assert topic_counts(log.messages)["/camera/depth"] == 2  # cycle 3 was lost with the process, 1-2 are whole
    assert all(not isinstance(m.data, bytes) for m in log.messages)  # all decoded from the file's schemas


def test_every_prefix_of_a_file_reads_without_error(tmp_path):
    path = tmp_path / "full.mcap"
    rec = Recorder(path)
    plan, chosen = make_plan()
    snapshots = []
    for cycle in (1, 2, 3):
        rec.log_frame(make_frame(seed=cycle), cycle)
        rec.log_plan(plan, cycle, chosen)
        rec.log_outcome(outcome(cycle, chosen))
        snapshots.append(path.read_bytes())  # what a SIGKILL right after this outcome would leave
    rec.close()
    data = path.read_bytes()
    for n, snap in enumerate(snapshots, start=1):
        assert data.startswith(snap)
        (tmp_path / "snap.mcap").write_bytes(snap)
        log = read_log(tmp_path / "snap.mcap")
        assert log.truncated and [m.data["cycle"] for m in by_topic(log.messages, "/cycle/summary")] == list(
            range(1, n + 1)
        )
    previous = -1
    for cut in sorted({*range(0, len(data), max(1, len(data) // 150)), len(data) - 1, len(data) - 8}):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        log = read_log(tmp_path / "cut.mcap")
        assert log.truncated
        n = len(by_topic(log.messages, "/cycle/summary"))
        assert n >= previous
        previous = n
    assert previous == 3  # cut inside the summary section: all cycles are still there


def test_corrupt_chunk_stops_reading_there(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path) as rec:
        for cycle in (1, 2):
            rec.log_frame(make_frame(seed=cycle), cycle)
            rec.log_outcome(outcome(cycle, None))
            if cycle == 1:
                first = path.stat().st_size
    data = bytearray(path.read_bytes())
    data[first + 200] ^= 0xFF  # inside cycle 2's chunk
    path.write_bytes(bytes(data))
    log = read_log(path)
    assert log.truncated and "unreadable record" in log.detail
    assert [m.data["cycle"] for m in by_topic(log.messages, "/cycle/summary")] == [1]


def test_not_mcap_and_empty_files(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello, this is not an mcap file")
    with pytest.raises(CellError, match="not an MCAP file"):
        read_log(bad)
    with pytest.raises(CellError, match="cannot open"):
        read_log(tmp_path / "missing.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert read_log(empty).messages == [] and read_log(empty).truncated


# -- lifecycle -----------------------------------------------------------------------------------------------


def test_uncreatable_file_gives_a_clear_cell_error(tmp_path):
    blocker = tmp_path / "logs"
    blocker.write_text("a file where the log directory should be")
    target = blocker / "run.mcap"
    with pytest.raises(CellError) as err:
        Recorder(target)
    assert str(target) in str(err.value) and "Fix:" in str(err.value)


def test_open_run_names_files_and_close_is_idempotent(tmp_path):
    a = Recorder.open_run(tmp_path / "logs", metadata={"seed": "3"})
    b = Recorder.open_run(tmp_path / "logs", prefix="bench")
    assert re.fullmatch(r"run-\d{8}-\d{6}-\d+\.mcap", a.path.name) and a.path.parent == tmp_path / "logs"
    assert b.path.name.startswith("bench-") and a.path != b.path
    a.close()
    a.close()
    with pytest.raises(CellError, match="closed"):
        a.log_event("info", "late")
    with b:
        b.log_event("info", "x")
    assert b.closed
    assert not read_log(a.path).truncated and read_log(a.path).metadata["run"]["seed"] == "3"
    assert topic_counts(read_messages(b.path)) == {"/log": 1}


def test_bad_inputs_are_rejected(tmp_path):
    with Recorder(tmp_path / "r.mcap") as rec:
        with pytest.raises(InputError):
            rec.log_cloud(np.zeros((4, 2)), 1)
        rec.log_robot(robot_state(), None)  # /tf now carries foxglove.FrameTransform
        with pytest.raises(InputError, match="/tf"):
            rec.log_cloud(np.zeros((4, 3)), 1, topic="/tf")


def test_structlog_processor_copies_events(tmp_path):
    structlog = pytest.importorskip("structlog")
    with Recorder(tmp_path / "s.mcap") as rec:
        logger = structlog.wrap_logger(
            structlog.PrintLogger(file=io.StringIO()),
            processors=[
                structlog.processors.add_log_level,
                rec.structlog_processor,
                structlog.processors.KeyValueRenderer(),
            ],
        )
        logger.error("arm fault", device="arm")
    entry = read_messages(tmp_path / "s.mcap")[0].data
    assert entry.level == InstalledLog.Level.ERROR and entry.message == "arm fault device=arm"


# -- the rotating recorder has the writer's whole interface ----------------------------------------------------


def _public(cls) -> set[str]:
    return {n for n in dir(cls) if not n.startswith("_")}


def test_rotating_recorder_has_every_recorder_method():
    import inspect

    from cell.recorder import RotatingRecorder
    from cell.recorder.rotating import FORWARDED

    assert _public(Recorder) <= _public(RotatingRecorder), _public(Recorder) - _public(RotatingRecorder)
    assert set(FORWARDED) <= _public(Recorder)
    for name in _public(Recorder):
        mine, theirs = getattr(RotatingRecorder, name), getattr(Recorder, name)
        if callable(theirs) and not isinstance(inspect.getattr_static(Recorder, name), classmethod):
            assert inspect.signature(mine) == inspect.signature(theirs), name
        else:
            assert type(inspect.getattr_static(RotatingRecorder, name)) is type(inspect.getattr_static(Recorder, name))


def test_rotating_recorder_forwards_every_call_and_skips_an_unloggable_record(tmp_path):
    from cell.recorder import RotatingRecorder

    frame = make_frame()
    plan, chosen = make_plan()
    rec = RotatingRecorder(tmp_path, metadata={"scene": "r"})
    rec.log_frame(frame, 1, T0)
    rec.log_cloud(np.zeros((5, 3)), 1, T0 + 1)
    rec.log_cloud(np.zeros((4, 2)), 1, T0 + 2)  # not (N, 3): skipped, logging goes on
    rec.log_plan(plan, 1, chosen, frame=frame, log_time_ns=T0 + 3)
    rec.log_robot(robot_state(), None, T0 + 4)
    rec.log_tree([("root", "RUNNING", "")], T0 + 5)
    rec.log_event("info", "hello", T0 + 6, cycle=1)
    rec.flush()
    rec.log_outcome(outcome(1, chosen), T0 + 7)
    rec.close()
    assert rec.failure is None and len(rec.paths) == 1
    counts = topic_counts(read_log(rec.path).messages)
    assert counts == {"/camera/depth": 1, "/camera/color": 1, "/camera/calibration": 1, "/tf": 2,
                      "/perception/bin_cloud": 1, "/perception/pga_tiles": 1, "/camera/pga_annotations": 1,
                      "/planning/grasps": 1, "/planning/plan": 1, "/robot/state": 1, "/tree/status": 1, "/log": 1,
                      "/cycle/summary": 1}
