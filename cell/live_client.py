"""A minimal Foxglove WebSocket viewer for checks (the tests and ``python -m cell.live_bench``): connects with the
``websockets`` package (``pip install websockets``; no Foxglove code), subscribes to every channel the server
advertises, and collects the binary message-data frames. Not an operator tool: use Foxglove for that."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from dataclasses import dataclass, field

#: The SDK's server speaks ``foxglove.sdk.v1``; older servers ``foxglove.websocket.v1`` (same ops used here).
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


@dataclass
class Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes


@dataclass
class Collected:
    server_info: dict = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)  # channel id -> channel
    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)  # topic -> [(log time, payload)]


def _schema_bytes(ch: dict) -> bytes:
    if ch.get("schemaEncoding") == "protobuf":
        return base64.b64decode(ch["schema"])
    return ch["schema"].encode()


def _websockets():
    try:
        import websockets
    except ImportError as err:
        from cell.errors import ConfigError

        raise ConfigError(f"the live-view check client needs the websockets package ({err}). Fix: pip install "
                          "websockets (or pip install -e .[dev])") from err
    return websockets


async def connect(url: str, timeout_s: float):
    websockets = _websockets()

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def collect(url: str, want: set[str] | None, timeout_s: float, connect_timeout_s: float = 60.0, *,
                  stop=None, stall: bool = False) -> Collected:
    """Messages until one of every topic in ``want`` (None: every advertised topic; an empty set: no end) arrived,
    the server closed, ``stop`` (a ``threading.Event``) was set, or ``timeout_s`` passed. ``stall``: subscribe,
    then read nothing more (a viewer that stopped reading; the server's queue for it fills)."""
    out = Collected()
    ws = await connect(url, connect_timeout_s)
    subs: dict[int, int] = {}  # subscription id -> channel id
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            if stall and subs:
                await asyncio.sleep(0.05)
                continue
            try:
                frame = await asyncio.wait_for(ws.recv(), min(max(deadline - time.monotonic(), 0.01), 0.2))
            except asyncio.TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the server closed: done
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    out.server_info = msg
                elif msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        c = Channel(ch["id"], ch["topic"], ch["encoding"], ch["schemaName"],
                                    ch.get("schemaEncoding", ""), _schema_bytes(ch))
                        out.channels[c.id] = c
                        sid = len(subs) + 1
                        subs[sid] = c.id
                        new.append({"id": sid, "channelId": c.id})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if frame[0] != OP_MESSAGE_DATA:
                continue
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            ch = out.channels[subs[sid]]
            out.messages.setdefault(ch.topic, []).append((log_time, bytes(frame[13:])))
            topics = want if want is not None else {c.topic for c in out.channels.values()}
            if topics and topics <= set(out.messages):
                break
    finally:
        if stall:
            ws.transport.abort()  # a stalled viewer cannot finish a closing handshake either
        else:
            await ws.close()
    return out


def collect_sync(url: str, want: set[str] | None, timeout_s: float, connect_timeout_s: float = 60.0,
                 **kwargs) -> Collected:
    return asyncio.run(collect(url, want, timeout_s, connect_timeout_s, **kwargs))


def decode(ch: Channel, payload: bytes):
    """The message as a protobuf object (from the advertised descriptor set) or a JSON value."""
    if ch.encoding == "json":
        return json.loads(payload)
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(ch.schema)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch.schema_name))
    return cls.FromString(payload)


def main(argv: list[str] | None = None) -> int:
    """``python -m cell.live_client ws://HOST:PORT``: connect, subscribe to everything, print messages per topic."""
    import signal
    import sys
    import threading

    from cell.cli_style import parser

    p = parser("python -m cell.live_client", main.__doc__.split(": ", 1)[1])
    p.add_argument("url", help="the server, e.g. ws://127.0.0.1:8765 (what --live printed)")
    p.add_argument("--seconds", type=float, default=30.0, help="listen this long at most")
    p.add_argument("--stall", action="store_true", help="subscribe, then stop reading (a viewer that hangs)")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    args = p.parse_args(argv)
    from cell.errors import CellError

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        col = collect_sync(args.url, set(), args.seconds, connect_timeout_s=args.seconds, stop=stop,
                           stall=args.stall)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"error: cannot connect to {args.url}: {err}. Fix: start the cell with --live and use the address "
              "it printed", file=sys.stderr)
        return 2
    counts = {t: len(v) for t, v in sorted(col.messages.items())}
    if args.json:
        print(json.dumps({"channels": len(col.channels), "messages": counts}))
    else:
        print(f"{len(col.channels)} channels advertised")
        for t, n in counts.items():
            print(f"  {t:28s} {n}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
