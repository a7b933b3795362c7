"""Axis-Neuron-style BVH broadcast over TCP (default 127.0.0.1:7001).

On connect a client gets the BVH HIERARCHY (the same text a BVH file of this layout starts
with), then one ASCII line per frame: `0 <avatar> v1 v2 ... vN ||` with the MOTION channel
values of that frame. Anything a client sends is read and ignored. A client that is too slow
(its send times out) or has gone away is dropped and counted in `faults`; the sink itself never
fails because of a client. Binds only the configured address.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading

import numpy as np

from edgemocap.frames import PoseResult
from edgemocap.sinks.base import PoseSink

log = logging.getLogger(__name__)

DEFAULT_PORT = 7001


class BvhStreamSink(PoseSink):
    name = "bvh_stream"

    def __init__(self, layout, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 avatar: str = "edgemocap", send_timeout_s: float = 0.5):
        super().__init__()
        self.layout = layout
        self.host = host
        self.port = int(port)
        self.avatar = avatar.replace(" ", "_")
        self.send_timeout_s = send_timeout_s
        self._server: socket.socket | None = None
        self._clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last = np.zeros(layout.channel_count)
        self._hierarchy = layout.hierarchy_text().encode("ascii")
        self.clients_served = 0

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port); port 0 in the config becomes the real port after open()."""
        return self._server.getsockname()[:2] if self._server else (self.host, self.port)

    def open(self) -> None:
        server = socket.create_server((self.host, self.port), reuse_port=False)
        server.settimeout(0.2)
        self._server = server
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="bvh-stream", daemon=True)
        self._thread.start()
        log.info("BVH stream on %s:%d", *self.address)

    def _serve(self) -> None:
        selector = selectors.DefaultSelector()
        selector.register(self._server, selectors.EVENT_READ, None)
        while not self._stop.is_set():
            for key, _ in selector.select(timeout=0.2):
                if key.fileobj is self._server:
                    self._accept(selector)
                else:
                    self._drain(selector, key.fileobj)
        selector.close()

    def _accept(self, selector) -> None:
        try:
            client, peer = self._server.accept()
        except (TimeoutError, BlockingIOError):
            return
        except OSError as exc:
            if not self._stop.is_set():
                log.warning("BVH stream accept failed: %s", exc)
            return
        client.settimeout(self.send_timeout_s)
        try:
            client.sendall(self._hierarchy)
        except OSError as exc:
            log.warning("BVH stream client %s dropped while sending the hierarchy: %s", peer,
                        exc)
            self.faults += 1
            client.close()
            return
        with self._lock:
            self._clients.append(client)
        selector.register(client, selectors.EVENT_READ, None)
        self.clients_served += 1
        log.info("BVH stream client %s connected", peer)

    def _drain(self, selector, client) -> None:
        try:
            data = client.recv(4096)
        except (TimeoutError, BlockingIOError):
            return
        except OSError:
            data = b""
        if not data:  # the client closed its side
            selector.unregister(client)
            self._drop(client, None)

    def _drop(self, client, reason) -> None:
        with self._lock:
            if client not in self._clients:
                return
            self._clients.remove(client)
        if reason is not None:
            self.faults += 1
            log.warning("BVH stream client dropped: %s", reason)
        try:
            client.close()
        except OSError:
            pass

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    def frame_line(self, result: PoseResult) -> bytes:
        from edgemocap.bvh import format_frame

        if result.ok and result.pose is not None:
            self._last = np.asarray(self.layout.frame_values(result.pose))
        return f"0 {self.avatar} {format_frame(self._last)} ||\n".encode("ascii")

    def write(self, result: PoseResult) -> None:
        line = self.frame_line(result)
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            try:
                client.sendall(line)
            except OSError as exc:  # BrokenPipe, ConnectionReset, timeout
                self._drop(client, exc)
        self.frames += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            clients, self._clients = self._clients, []
        for client in clients:
            try:
                client.close()
            except OSError:
                pass
        if self._server is not None:
            self._server.close()
            self._server = None
