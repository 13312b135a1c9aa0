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
- ``controls=True`` on a loopback host: the page's live controls (pause, resume, speed, push; see
  :mod:`wbc_dcm.viz.live`): ``/static/`` serves Meshcat's page with ``controls.html`` added, a
  WebSocket at ``/wbc/control`` on the same port takes the page's controls, and every reply to the
  parent's ZMQ requests carries those queued since the last one; a ``wbc_status`` entry of a batch
  goes to the pages. On any other host (or ``controls=False``) none of it exists: Meshcat's page as
  it is, no control socket (view-only);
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
STATUS = "wbc_status"  # a batch entry: the run's status (JSON) for the pages' controls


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
    ``host``, ``controls`` (the page has live controls: asked for and on loopback), ``proc`` (the
    :class:`subprocess.Popen`), ``pid``.
    """

    def __init__(self, host: str = "127.0.0.1", port: int | None = None, timeout: float = 15.0,
                 controls: bool = False):
        host = bind_address(host)
        self.host = host
        self._log = tempfile.TemporaryFile()
        cmd = [sys.executable, "-u", "-m", "wbc_dcm.viz.server", "--host", host, "--port", str(port or 0)]
        if controls and is_loopback(host):
            cmd.append("--controls")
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
        self.controls = fields.get("controls") == "1"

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


CONTROL_PATH = "/wbc/control"  # the page's control WebSocket, on the page's own port


def page_html() -> str:
    """Meshcat's ``index.html`` with the live controls (``viz/controls.html``) before ``</body>``."""
    from meshcat.servers.zmqserver import VIEWER_HTML, VIEWER_ROOT

    with open(os.path.join(VIEWER_ROOT, VIEWER_HTML), encoding="utf-8") as f:
        page = f.read()
    with open(os.path.join(os.path.dirname(__file__), "controls.html"), encoding="utf-8") as f:
        controls = f.read()
    head, sep, tail = page.rpartition("</body>")
    if not sep:
        raise ServerError(f"meshcat's {VIEWER_HTML} has no </body> to add the controls to")
    return head + controls + sep + tail


def _make_bridge(host: str, port: int, controls: bool = False):
    """A ZMQWebSocketBridge whose web app listens on ``host`` only and whose ZMQ socket is on loopback;
    with ``controls`` (loopback hosts only) the page's live controls (see the module docstring)."""
    import json

    import tornado.ioloop
    import tornado.web
    import tornado.websocket
    import zmq
    from meshcat.servers import zmqserver as zs
    from meshcat.servers.tree import SceneTree, find_node

    from .live import MAX_MESSAGE, ControlError, encode_reply, parse_control

    controls = controls and is_loopback(host)

    class Page(tornado.web.RequestHandler):
        def initialize(self, html: str):
            self.html = html

        def get(self):
            self.set_header("Cache-Control", "no-store, no-cache, must-revalidate, max-age=0")
            self.set_header("Content-Type", "text/html; charset=utf-8")
            self.write(self.html)

    class ControlSocket(tornado.websocket.WebSocketHandler):
        """The page's controls in, the run's status out. Only this server's own page may connect:
        its ``Host`` and ``Origin`` must name this loopback address and port."""

        def initialize(self, bridge):
            self.bridge = bridge

        @property
        def max_message_size(self) -> int:
            return MAX_MESSAGE

        def prepare(self):  # every client (a browser also sends an Origin: check_origin below)
            if self.request.host not in self.bridge.own_hosts:
                raise tornado.web.HTTPError(403)

        def check_origin(self, origin: str) -> bool:
            from urllib.parse import urlparse

            return urlparse(origin).netloc in self.bridge.own_hosts

        def open(self):
            self.bridge.control_sockets.add(self)
            if self.bridge.last_status is not None:
                self.write_message(self.bridge.last_status)

        def on_message(self, message):
            try:
                self.bridge.control_queue.append(parse_control(message))
            except ControlError as e:
                self.write_message(json.dumps({"error": str(e)}))

        def on_close(self):
            self.bridge.control_sockets.discard(self)

    class Bridge(zs.ZMQWebSocketBridge):
        def __init__(self):  # noqa: D401  (replaces the parent's: no port scan on all interfaces)
            self.host = host
            self.controls = controls
            self.control_queue: list[dict] = []  # from the pages, until the parent's next request
            self.control_sockets: set = set()
            self.last_status: str | None = None  # the run's last status, for a page that opens late
            self.websocket_pool = set()
            self.app = self.make_app()
            self.ioloop = tornado.ioloop.IOLoop.current()
            self.zmq_socket, self.zmq_stream, _ = self.setup_zmq("tcp://127.0.0.1:*")
            self.zmq_url = self.zmq_socket.getsockopt_string(zmq.LAST_ENDPOINT)
            self.fileserver_port = self._listen(port)
            self.web_url = f"http://{url_host(host)}:{self.fileserver_port}/static/"  # where it listens
            self.own_hosts = {f"{url_host(host)}:{self.fileserver_port}", f"localhost:{self.fileserver_port}"}
            self.tree = SceneTree()

        def make_app(self):
            routes = []
            if self.controls:
                routes += [(r"/static/(?:index\.html)?", Page, {"html": page_html()}),
                           (CONTROL_PATH, ControlSocket, {"bridge": self})]
            routes += [(r"/static/(.*)", zs.StaticFileHandlerNoCache,
                        {"path": zs.VIEWER_ROOT, "default_filename": zs.VIEWER_HTML}),
                       (r"/", zs.WebSocketHandler, {"bridge": self})]
            return tornado.web.Application(routes)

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

        def _reply(self) -> None:
            """``ok``, with the controls the pages sent since the last reply."""
            self.zmq_socket.send(encode_reply(self.control_queue))
            self.control_queue = []

        def _status(self, data: bytes) -> None:
            if not self.controls:
                return
            self.last_status = data.decode("utf-8")
            for ws in list(self.control_sockets):
                ws.write_message(self.last_status)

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
                        elif c == STATUS:
                            self._status(data)
                except ValueError as e:
                    self.zmq_socket.send(f"error: {e}".encode())
                    return
                self._reply()
            elif cmd in zs.MESHCAT_COMMANDS and len(frames) == 3:
                self._apply(cmd, frames[1], frames[2])
                self._reply()
            elif cmd == "ping":
                self._reply()
            else:
                super().handle_zmq(frames)

    return Bridge()


def _child_main(argv=None) -> int:
    import argparse
    import threading

    ap = argparse.ArgumentParser(prog="python -m wbc_dcm.viz.server")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--controls", action="store_true", help="the page's live controls (loopback hosts only)")
    a = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        bridge = _make_bridge(a.host, a.port, a.controls)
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
    print(f"ready zmq_url={bridge.zmq_url} web_url={bridge.web_url} port={bridge.fileserver_port} "
          f"controls={int(bridge.controls)}", flush=True)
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
