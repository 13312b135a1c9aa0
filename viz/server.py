"""A Meshcat server bound to 127.0.0.1, run as a child process that cannot outlive its parent.

meshcat-python's own server (``meshcat.Visualizer()`` / ``meshcat-server``) listens for the web page
on every interface. :class:`MeshcatServer` starts meshcat 0.3.2's ``ZMQWebSocketBridge`` logic in a
child process (``python -m wbc_dcm.viz.server``) with:

- the web page (HTTP + WebSocket) listening on ``host`` only: an IP address (default ``127.0.0.1``;
  ``""`` and ``localhost`` mean ``127.0.0.1``; a wider one such as ``0.0.0.0`` is an explicit choice
  of the caller, see :func:`bind_address`), never a name to look up (a bad host fails at once); the
  ZMQ command socket always on ``127.0.0.1`` at a port the kernel picks;
- ``web_url`` names the address it listens on (``http://0.0.0.0:7000/static/`` for every IPv4
  interface; :func:`listening_on` says which interfaces those are);
- ``port=None``: the first free port from 7000 (100 tried, then any free port); an explicit port in
  use is a :class:`~wbc_dcm.errors.WbcError` that says so (never a hang: binding fails at once,
  and the parent waits for the child's ready line at most ``timeout`` s);
- a ``batch`` command (one ZMQ message, one round trip, for many scene commands) next to Meshcat's own;
- lifetime tied to the parent: the child exits when its stdin pipe closes (the parent called
  :meth:`MeshcatServer.close`, exited, or was killed, even by SIGKILL), and on SIGTERM. It ignores
  SIGINT, so a Ctrl-C in the terminal lets the parent shut it down in order.
"""

from __future__ import annotations

import ipaddress
import os
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import time

DEFAULT_PORT = 7000
PORT_TRIES = 100


LOOPBACK = "127.0.0.1"


def bind_address(host: str | None) -> str:
    """The IP address the page will listen on for ``host``: ``""``/None/``localhost`` -> 127.0.0.1,
    an IPv4/IPv6 literal as it is (IPv6 may be bracketed); anything else a WbcError at once (names
    are not looked up: a resolver can take 15 s to fail)."""
    h = (host or "").strip()
    if h in ("", "localhost"):
        return LOOPBACK
    try:
        return str(ipaddress.ip_address(h[1:-1] if h.startswith("[") and h.endswith("]") else h))
    except ValueError:
        raise _wbc_error(f"--host: {host!r} is not an IP address of this machine (e.g. 127.0.0.1, ::1, 0.0.0.0); "
                         "host names are not looked up") from None


def is_loopback(address: str) -> bool:
    return ipaddress.ip_address(address).is_loopback


def url_host(address: str) -> str:
    """``address`` as the host part of a URL (IPv6 in brackets)."""
    return f"[{address}]" if ":" in address else address


def listening_on(address: str) -> str:
    """Which interfaces a page bound to ``address`` is reachable on, in words: the wildcard
    addresses name every interface of the machine (``socket.if_nameindex``)."""
    ip = ipaddress.ip_address(address)
    if ip.is_unspecified:
        try:
            names = ", ".join(n for _, n in socket.if_nameindex())
        except OSError:
            names = "unknown"
        return f"every IPv{ip.version} interface of this machine ({names})"
    return f"{address} only" + (" (loopback)" if ip.is_loopback else "")


class ServerError(Exception):
    """Raised in the child; reported to the parent on the ready line."""


def _wbc_error(msg: str):
    from wbc_dcm.errors import WbcError

    return WbcError(msg)


class MeshcatServer:
    """Child process serving the Meshcat page on ``host:port`` (see the module docstring).

    Attributes after start: ``web_url`` (``http://HOST:PORT/static/``), ``zmq_url``, ``port``,
    ``host``, ``proc`` (the :class:`subprocess.Popen`), ``pid``.
    """

    def __init__(self, host: str = "127.0.0.1", port: int | None = None, timeout: float = 15.0):
        host = bind_address(host)
        self.host = host
        self._log = tempfile.TemporaryFile()
        cmd = [sys.executable, "-u", "-m", "wbc_dcm.viz.server", "--host", host, "--port", str(port or 0)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                     close_fds=True)
        self.pid = self.proc.pid
        try:
            line = self._ready_line(timeout)
        except BaseException:
            self.close()
            raise
        if not line.startswith("ready "):
            self.close()
            raise _wbc_error(f"meshcat server: {line.removeprefix('error: ') or self._stderr_tail()}")
        fields = dict(kv.split("=", 1) for kv in line.split()[1:])
        self.zmq_url, self.web_url, self.port = fields["zmq_url"], fields["web_url"], int(fields["port"])

    def _ready_line(self, timeout: float) -> str:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        buf = b""
        try:
            while b"\n" not in buf:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise _wbc_error(f"meshcat server did not start within {timeout:.0f} s")
                if sel.select(min(left, 0.2)):
                    chunk = os.read(self.proc.stdout.fileno(), 4096)
                    if not chunk:
                        raise _wbc_error(f"meshcat server exited at start: {self._stderr_tail()}")
                    buf += chunk
                elif self.proc.poll() is not None:
                    raise _wbc_error(f"meshcat server exited at start (status {self.proc.returncode}): "
                                     f"{self._stderr_tail()}")
        finally:
            sel.close()
        return buf.split(b"\n", 1)[0].decode().strip()

    def _stderr_tail(self) -> str:
        try:
            self._log.seek(0)
            lines = [ln for ln in self._log.read().decode(errors="replace").splitlines() if ln.strip()]
            return lines[-1] if lines else "no output"
        except (OSError, ValueError):
            return "no output"

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, timeout: float = 3.0) -> None:
        """Stop the child (close its stdin; then SIGTERM; then SIGKILL) and reap it. Idempotent."""
        p = self.proc
        if p is None:
            return
        for f in (p.stdin, p.stdout):
            try:
                if f is not None:
                    f.close()
            except OSError:
                pass
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        try:
            self._log.close()
        except OSError:
            pass
        self.proc = None

    def __del__(self):
        try:
            self.close(timeout=1.0)
        except Exception:
            pass


def decode_batch(buf: bytes):
    """Inverse of :func:`wbc_dcm.viz.viewer.encode_batch`: yields ``(kind: str, path: bytes, data: bytes)``."""
    import struct

    i, n = 0, len(buf)
    while i < n:
        if i + 12 > n:
            raise ValueError("truncated batch")
        a, b, c = struct.unpack_from(">III", buf, i)
        i += 12
        if i + a + b + c > n:
            raise ValueError("truncated batch")
        yield buf[i:i + a].decode(), buf[i + a:i + a + b], buf[i + a + b:i + a + b + c]
        i += a + b + c


# ---- the child ----------------------------------------------------------------------------------


def _make_bridge(host: str, port: int):
    """A ZMQWebSocketBridge whose web app listens on ``host`` only and whose ZMQ socket is on loopback."""
    import tornado.ioloop
    import tornado.web
    import zmq
    from meshcat.servers import zmqserver as zs
    from meshcat.servers.tree import SceneTree, find_node

    class Bridge(zs.ZMQWebSocketBridge):
        def __init__(self):  # noqa: D401  (replaces the parent's: no port scan on all interfaces)
            self.host = host
            self.websocket_pool = set()
            self.app = self.make_app()
            self.ioloop = tornado.ioloop.IOLoop.current()
            self.zmq_socket, self.zmq_stream, _ = self.setup_zmq("tcp://127.0.0.1:*")
            self.zmq_url = self.zmq_socket.getsockopt_string(zmq.LAST_ENDPOINT)
            self.fileserver_port = self._listen(port)
            self.web_url = f"http://{url_host(host)}:{self.fileserver_port}/static/"  # where it listens
            self.tree = SceneTree()

        def _listen(self, port: int) -> int:
            if port:
                try:
                    self.app.listen(port, address=host)
                except OSError as e:
                    raise ServerError(f"port {port} on {host} is in use or not allowed ({e.strerror}); "
                                      "choose another --port or omit it for the next free one") from None
                return port
            for p in range(DEFAULT_PORT, DEFAULT_PORT + PORT_TRIES):
                try:
                    self.app.listen(p, address=host)
                    return p
                except OSError:
                    continue
            server = self.app.listen(0, address=host)
            return next(iter(server._sockets.values())).getsockname()[1]

        def _apply(self, cmd: str, path_b: bytes, data: bytes) -> None:
            path = [x for x in path_b.decode("utf-8").split("/") if x]
            node = find_node(self.tree, path)
            if not (cmd == "set_object" and node.object is not None and node.object == data):
                for ws in list(self.websocket_pool):
                    ws.write_message(data, binary=True)
            if cmd == "set_transform":
                node.transform = data
            elif cmd == "set_object":
                node.object = data
                node.properties = []
            elif cmd == "set_property":
                node.properties.append(data)
            elif cmd == "set_animation":
                node.animation = data
            elif cmd == "delete":
                if path:
                    parent = find_node(self.tree, path[:-1])
                    if path[-1] in parent:
                        del parent[path[-1]]
                else:
                    self.tree = SceneTree()

        def handle_zmq(self, frames):
            cmd = frames[0].decode("utf-8")
            if cmd == "batch":
                try:
                    for c, path_b, data in decode_batch(b"".join(bytes(f) for f in frames[1:])):
                        if c in zs.MESHCAT_COMMANDS:
                            self._apply(c, path_b, data)
                except ValueError as e:
                    self.zmq_socket.send(f"error: {e}".encode())
                    return
                self.zmq_socket.send(b"ok")
            elif cmd in zs.MESHCAT_COMMANDS and len(frames) == 3:
                self._apply(cmd, frames[1], frames[2])
                self.zmq_socket.send(b"ok")
            elif cmd == "ping":
                self.zmq_socket.send(b"ok")
            else:
                super().handle_zmq(frames)

    return Bridge()


def _child_main(argv=None) -> int:
    import argparse
    import threading

    ap = argparse.ArgumentParser(prog="python -m wbc_dcm.viz.server")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0)
    a = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        bridge = _make_bridge(a.host, a.port)
    except ServerError as e:
        print(f"error: {e}", flush=True)
        return 2
    except Exception as e:  # noqa: BLE001  (reported to the parent on one line)
        print(f"error: {type(e).__name__}: {e}", flush=True)
        return 2
    loop = bridge.ioloop

    def stop(*_):
        loop.add_callback(loop.stop)

    signal.signal(signal.SIGTERM, stop)

    def watch_stdin():  # the parent's end of the pipe closes when it closes us, exits or dies
        try:
            while sys.stdin.buffer.read(4096):
                pass
        except (OSError, ValueError):
            pass
        loop.add_callback(loop.stop)

    threading.Thread(target=watch_stdin, daemon=True).start()
    print(f"ready zmq_url={bridge.zmq_url} web_url={bridge.web_url} port={bridge.fileserver_port}", flush=True)
    sys.stdout.close()  # nothing else goes to the parent's pipe
    try:
        loop.start()
    finally:
        try:
            bridge.zmq_socket.close(linger=0)
        except Exception:  # noqa: BLE001
            pass
    return 0


if __name__ == "__main__":
    os._exit(_child_main())
