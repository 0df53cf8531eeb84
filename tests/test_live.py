"""The live view: the recorder hands the live server the MCAP's exact messages and schemas; a sim run with
``--live`` serves every topic to a WebSocket client (foxglove protocol, the ``websockets`` package); a viewer
that vanishes or stops reading does not disturb the run."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

import tests.test_recorder as tr
from cell.errors import ConfigError
from cell.live import DEFAULT_ADDRESS, LiveAddress, LiveServer, parse_address
from cell.live_client import collect, collect_sync, connect, decode
from cell.recorder import TOPICS, Recorder, topic_schemas

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("text, host, port", [
    ("127.0.0.1:8765", "127.0.0.1", 8765), ("0.0.0.0:9000", "0.0.0.0", 9000), ("9001", "127.0.0.1", 9001),
    (":9002", "127.0.0.1", 9002), ("cellpc", "cellpc", 8765), ("[::1]:8766", "::1", 8766), ("[::1]", "::1", 8765),
])
def test_live_addresses(text, host, port):
    assert parse_address(text) == LiveAddress(host, port)
    assert DEFAULT_ADDRESS == "127.0.0.1:8765"


@pytest.mark.parametrize("text", ["host:port", "h:70000", "::1:80", "h:"])
def test_bad_live_address_names_the_flag(text):
    with pytest.raises(ConfigError, match="--live"):
        parse_address(text)


class FakeLive:
    def __init__(self):
        self.channels: dict[str, tuple] = {}
        self.messages: list[tuple[str, bytes, int]] = []

    def channel(self, topic, *spec):
        self.channels.setdefault(topic, spec)

    def publish(self, topic, data, t):
        self.messages.append((topic, bytes(data), int(t)))


def test_live_gets_the_files_messages_and_schemas_byte_for_byte(tmp_path, monkeypatch):
    live = FakeLive()
    monkeypatch.setattr(tr, "Recorder", lambda *a, **k: Recorder(*a, live=live, **k))
    path = tmp_path / "run.mcap"
    tr.write_run(path)
    with path.open("rb") as f:
        file_msgs = [(ch.topic, bytes(m.data), m.log_time) for _s, ch, m in make_reader(f).iter_messages(
            log_time_order=False)]
    with path.open("rb") as f:
        schemas = {ch.topic: (s.name, ch.message_encoding, s.encoding, bytes(s.data))
                   for s, ch, _m in make_reader(f).iter_messages()}
    assert live.messages == file_msgs
    assert live.channels == schemas
    # What the server advertises up front is what the file stores, for every topic the file has.
    advertised = topic_schemas(record_images=True)
    assert set(advertised) == set(TOPICS.values())
    for topic, spec in schemas.items():
        assert advertised[topic] == spec, topic


def test_without_the_sdk_live_names_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)
    with pytest.raises(ConfigError, match="pip install foxglove-sdk"):
        LiveServer(LiveAddress("127.0.0.1", 0))


def test_server_advertises_every_topic_read_only_and_a_stalled_viewer_does_not_block():
    with LiveServer(LiveAddress("127.0.0.1", 0), backlog=8) as live:
        stop = threading.Event()
        stalled = threading.Thread(target=collect_sync, args=(live.url, set(), 30.0),
                                   kwargs={"stop": stop, "stall": True}, daemon=True)
        stalled.start()
        deadline = time.monotonic() + 20
        while not live.subscribed():
            assert time.monotonic() < deadline, "the stalled viewer never subscribed"
            time.sleep(0.02)
        # 2000 depth-sized messages to a viewer that reads nothing: the server drops, publish never waits.
        blob = bytes(640 * 480 * 2)
        t0 = time.perf_counter()
        for i in range(2000):
            live.publish(TOPICS["depth"], blob, i)
        per_msg = (time.perf_counter() - t0) / 2000
        reader = asyncio.run(_server_info(live.url))
        stop.set()
        stalled.join(10)
    assert per_msg < 0.005, f"publish took {per_msg * 1e3:.2f} ms per message with a stalled viewer"
    assert live.errors == 0
    info, channels = reader
    assert info["capabilities"] == []  # no client publishing, parameters or services: viewers cannot command
    assert {c["topic"] for c in channels} == set(TOPICS.values())


async def _server_info(url: str):
    ws = await connect(url, 10)
    try:
        info = json.loads(await ws.recv())
        adv = json.loads(await ws.recv())
        return info, adv["channels"]
    finally:
        await ws.close()


async def _vanish(url: str) -> int:
    """Subscribe to everything, take a few messages, then drop the connection without a goodbye."""
    ws = await connect(url, 90)
    got = 0
    try:
        while got < 3:
            frame = await asyncio.wait_for(ws.recv(), 90)
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": 100 + i, "channelId": c["id"]} for i, c in enumerate(msg["channels"])]}))
            else:
                got += 1
    finally:
        ws.transport.abort()
    return got


async def _two_viewers(url: str):
    return await asyncio.gather(collect(url, None, 240.0, 90.0), _vanish(url))


@pytest.mark.sim
@pytest.mark.slow
def test_sim_run_serves_every_topic_and_a_vanishing_viewer_does_not_disturb_it(tmp_path):
    cmd = [sys.executable, "-m", "cell.run", "--backend", "sim", "--objects", "2", "--seed", "1", "--max-cycles", "1",
           "--log-dir", str(tmp_path / "logs"), "--summary", str(tmp_path / "s.json"), "--live", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    url = None
    for line in proc.stderr:
        err_lines.append(line)
        m = re.search(r"live view: (ws://\S+)", line)
        if m:
            url = m.group(1)
            break
    assert url, "".join(err_lines)
    drain = threading.Thread(target=lambda: err_lines.extend(proc.stderr), daemon=True)
    drain.start()
    collected, vanished = asyncio.run(_two_viewers(url))
    assert proc.wait(240) == 0, "".join(err_lines)
    assert vanished == 3
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["cycles"] == 1
    # Every topic of the MCAP is advertised with the file's schema and reached the viewer, and decodes.
    path = Path(s["mcap"])
    with path.open("rb") as f:
        file_schemas = {ch.topic: (s_.name, ch.message_encoding, s_.encoding, bytes(s_.data))
                        for s_, ch, _m in make_reader(f).iter_messages()}
    by_topic = {c.topic: c for c in collected.channels.values()}
    assert set(file_schemas) <= set(by_topic)
    for topic, (name, enc, schema_enc, data) in file_schemas.items():
        ch = by_topic[topic]
        assert (ch.schema_name, ch.encoding, ch.schema_encoding, ch.schema) == (name, enc, schema_enc, data), topic
        assert collected.messages.get(topic), f"no message on {topic}"
        decode(ch, collected.messages[topic][0][1])
    # The one cycle summary is the file's, byte for byte.
    with path.open("rb") as f:
        file_cycle = [bytes(m.data) for _s, ch, m in make_reader(f).iter_messages(topics=[TOPICS["cycle"]])]
    assert [p for _t, p in collected.messages[TOPICS["cycle"]]] == file_cycle
    assert decode(by_topic[TOPICS["cycle"]], file_cycle[0])["cycle"] == 1


def test_a_taken_port_ends_the_command_at_start_naming_the_flag(tmp_path, capsys):
    import socket

    from cell.run import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = main(["--backend", "sim", "--objects", "1", "--max-cycles", "1", "--live", f"127.0.0.1:{port}",
                     "--log-dir", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 2 and f"--live 127.0.0.1:{port}" in err and "Fix:" in err and "Traceback" not in err
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())  # nothing recorded
