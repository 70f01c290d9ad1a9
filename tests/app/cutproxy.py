"""A small TCP proxy that cuts connections at chosen byte offsets, as a phone's network would.

Real sockets and threads only. Offsets count the client->server bytes of all connections
together, so one seeded list of offsets cuts a sequence of requests (creation POST, HEADs,
PATCH bodies) at reproducible places. At a cut the proxy forwards exactly up to the offset,
calls `on_cut` (the SIGKILL test kills the server there), then resets both sockets
(SO_LINGER 0: a TCP RST, no orderly FIN). While the upstream is down, new connections are
closed at once, which the client sees as a failed request.
"""

import contextlib
import socket
import struct
import threading
from collections.abc import Callable, Iterable

RECV_BYTES = 256 * 1024


class _Pair:
    """One proxied connection: the client's socket and ours to the server."""

    def __init__(self, client: socket.socket, server: socket.socket) -> None:
        self.client = client
        self.server = server
        self._lock = threading.Lock()
        self._half_closed = 0
        self._closed = False

    def send(self, sock: socket.socket, data: bytes) -> bool:
        try:
            sock.sendall(data)
        except OSError:
            self.abort()
            return False
        return True

    def half_close(self, sock: socket.socket) -> None:
        """One direction ended in an orderly way: pass the FIN on; close after both did."""
        with self._lock:
            if self._closed:
                return
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_WR)
            self._half_closed += 1
            if self._half_closed < 2:
                return
            self._closed = True
        self.client.close()
        self.server.close()

    def abort(self) -> None:
        """Reset both connections at once (RST), waking the other direction's recv()."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        linger = struct.pack("ii", 1, 0)
        for sock in (self.client, self.server):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, linger)
                sock.shutdown(socket.SHUT_RD)  # wakes a recv() blocked in the other thread
            sock.close()


class CutProxy:
    """Forwards 127.0.0.1:<port> to `upstream`, cutting at each offset of `cut_offsets`."""

    def __init__(
        self,
        upstream: tuple[str, int],
        cut_offsets: Iterable[int],
        on_cut: Callable[[int], None] | None = None,
    ) -> None:
        self.upstream = upstream
        self._pending = sorted(cut_offsets)
        self._on_cut = on_cut
        self._lock = threading.Lock()
        self.forwarded_bytes = 0
        self.cuts_done: list[int] = []
        self.connections = 0
        self.refused = 0  # connections closed at once because the upstream was down
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.2)
        self.port: int = self._listener.getsockname()[1]
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._acceptor = threading.Thread(target=self._accept_loop, name="cutproxy-accept")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def cuts_left(self) -> int:
        with self._lock:
            return len(self._pending)

    def __enter__(self) -> "CutProxy":
        self._acceptor.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stopping.set()
        self._acceptor.join(timeout=10)
        self._listener.close()
        for thread in self._threads:
            thread.join(timeout=10)

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            client.settimeout(None)
            try:
                server = socket.create_connection(self.upstream, timeout=5)
            except OSError:
                self.refused += 1
                client.close()
                continue
            server.settimeout(None)
            pair = _Pair(client, server)
            for target in (self._client_to_server, self._server_to_client):
                thread = threading.Thread(target=target, args=(pair,), daemon=True)
                thread.start()
                self._threads.append(thread)
            self._threads = [t for t in self._threads if t.is_alive()]

    def _client_to_server(self, pair: _Pair) -> None:
        while True:
            try:
                data = pair.client.recv(RECV_BYTES)
            except OSError:
                pair.abort()
                return
            if not data:
                pair.half_close(pair.server)
                return
            cut_at = None
            with self._lock:
                start = self.forwarded_bytes
                if self._pending and start + len(data) >= self._pending[0]:
                    cut_at = self._pending.pop(0)
                    data = data[: cut_at - start]
                    self.cuts_done.append(cut_at)
                self.forwarded_bytes += len(data)
            if data and not pair.send(pair.server, data):
                return
            if cut_at is not None:
                if self._on_cut is not None:
                    self._on_cut(cut_at)
                pair.abort()
                return

    def _server_to_client(self, pair: _Pair) -> None:
        while True:
            try:
                data = pair.server.recv(RECV_BYTES)
            except OSError:
                pair.abort()
                return
            if not data:
                pair.half_close(pair.client)
                return
            if not pair.send(pair.client, data):
                return
