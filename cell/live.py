"""A live, read-only view of a running cell: a Foxglove WebSocket server (the official ``foxglove-sdk``).

``--live [HOST:PORT]`` on ``cell.run`` and ``cell.soak`` starts one. The recorder hands it every message it
writes to the MCAP file, byte for byte (same topics, same schemas: the Foxglove protobuf descriptors and our
JSON Schemas), so ``docs/foxglove-layout.json`` shows a running cell as it shows a file. Every topic the
recorder can write is advertised at start, so a viewer can subscribe before the first cycle.

Never slows the tree: :meth:`LiveServer.publish` hands the bytes to the SDK, whose server keeps a bounded
queue per client (``backlog`` messages) and drops the oldest message when a client does not keep up; a dead
client is dropped by the server. Nothing in the run waits for a viewer. The server advertises no client
capabilities (no client publishing, parameters or services): viewers cannot command the cell.

Bound to 127.0.0.1 unless another address is asked for: the protocol has no authentication, so serve other
machines only on a network you trust (or through an SSH tunnel, docs/live-view.md).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from cell.errors import ConfigError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: Messages the SDK buffers per client before it drops the oldest (a cycle writes ~20-40 messages).
DEFAULT_BACKLOG = 256


@dataclass(frozen=True)
class LiveAddress:
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"


def parse_address(text: str) -> LiveAddress:
    """``HOST:PORT``, ``HOST`` or ``:PORT`` / ``PORT`` (missing parts take 127.0.0.1 and 8765; port 0 = any
    free port). Raises :class:`ConfigError` naming ``--live``."""
    raw = str(text).strip()
    host, port_text = DEFAULT_HOST, str(DEFAULT_PORT)
    if raw.isdigit():
        port_text = raw
    elif raw.startswith("[") and "]" in raw:  # [::1]:8765
        host, _, rest = raw[1:].partition("]")
        if rest:
            if not rest.startswith(":"):
                raise ConfigError(f"--live {raw!r}: expected HOST:PORT, e.g. 127.0.0.1:8765 or [::1]:8765")
            port_text = rest[1:]
    elif raw.count(":") == 1:
        h, port_text = raw.split(":")
        host = h or DEFAULT_HOST
    elif raw.count(":") > 1:
        raise ConfigError(f"--live {raw!r}: write an IPv6 address in brackets, e.g. [::1]:8765")
    elif raw:
        host = raw
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"--live {raw!r}: the port must be a number from 0 to 65535, e.g. 127.0.0.1:8765")
    if not host:
        raise ConfigError(f"--live {raw!r}: empty host; e.g. 127.0.0.1:8765")
    return LiveAddress(host, int(port_text))


def _import_sdk():
    try:
        import foxglove
    except ImportError as err:
        raise ConfigError(
            f"--live needs the Foxglove SDK ({err}). Fix: pip install foxglove-sdk (it is a dependency of "
            "binpick: reinstall with pip install -e .)") from err
    return foxglove


class LiveServer:
    """The WebSocket server and one SDK channel per topic, in a context of its own (nothing else logs to it).

    ``channel(...)`` and ``publish(...)`` are what :class:`cell.recorder.Recorder` calls; neither raises (a
    failure of the live view is counted in ``errors`` and never reaches the run)."""

    def __init__(self, address: LiveAddress, *, backlog: int = DEFAULT_BACKLOG, name: str = "binpick cell",
                 advertise: bool = True, record_images: bool = True) -> None:
        fg = _import_sdk()
        self._fg = fg
        self.address = address
        self._ctx = fg.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, object] = {}
        self.published = 0
        #: Wall time spent in :meth:`publish` (what the live view costs the run loop), s.
        self.publish_s = 0.0
        self.errors = 0
        self.last_error = ""
        try:
            self._server = fg.start_server(name=name, host=address.host, port=address.port, context=self._ctx,
                                           capabilities=[], message_backlog_size=int(backlog))
        except Exception as err:  # noqa: BLE001 - the SDK raises its own error types (address in use ...)
            raise ConfigError(f"--live {address}: cannot start the Foxglove WebSocket server: {err}. Fix: choose "
                              f"another port (--live {address.host}:0 takes any free one) or stop what uses "
                              f"{address}") from err
        self.port = int(self._server.port)
        if advertise:
            from cell.recorder import topic_schemas

            for topic, spec in topic_schemas(record_images).items():
                self.channel(topic, *spec)

    @property
    def url(self) -> str:
        host = f"[{self.address.host}]" if ":" in self.address.host else self.address.host
        return f"ws://{host}:{self.port}"

    def channel(self, topic: str, schema_name: str, message_encoding: str, schema_encoding: str,
                schema_data: bytes) -> None:
        """Advertise ``topic`` (once; a topic keeps its first schema)."""
        with self._lock:
            if topic in self._channels:
                return
            try:
                schema = self._fg.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data))
                self._channels[topic] = self._fg.Channel(topic, message_encoding=message_encoding, schema=schema,
                                                         context=self._ctx)
            except Exception as err:  # noqa: BLE001
                self._error(err)

    def publish(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Hand one message to the server; returns at once whether or not anyone listens."""
        ch = self._channels.get(topic)
        if ch is None:
            return
        t0 = time.perf_counter()
        try:
            ch.log(data, log_time=int(log_time_ns))
            self.published += 1
        except Exception as err:  # noqa: BLE001
            self._error(err)
        self.publish_s += time.perf_counter() - t0

    def subscribed(self) -> bool:
        """True when at least one client subscribes to at least one topic."""
        return any(ch.has_sinks() for ch in list(self._channels.values()))

    def _error(self, err: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(err).__name__}: {err}"

    def close(self, linger_s: float = 0.3) -> None:
        """Stop the server; while a client is subscribed, first wait ``linger_s`` so the last messages (the run
        summary) can leave. Idempotent."""
        server, self._server = getattr(self, "_server", None), None
        if server is None:
            return
        try:
            if linger_s > 0 and self.subscribed():
                time.sleep(linger_s)
            for ch in self._channels.values():
                ch.close()
            server.stop()
        except Exception as err:  # noqa: BLE001
            self._error(err)

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_live(text: str | None, record_images: bool = True, echo=None) -> LiveServer | None:
    """The server for a ``--live`` value (None: no live view); says where it listens on stderr (or ``echo``)."""
    if text is None:
        return None
    server = LiveServer(parse_address(text), record_images=record_images)
    msg = (f"live view: {server.url} (read-only; in Foxglove: Open connection > Foxglove WebSocket; "
           "layout docs/foxglove-layout.json)")
    if echo is None:
        import sys

        print(msg, file=sys.stderr, flush=True)
    else:
        echo(msg)
    return server
