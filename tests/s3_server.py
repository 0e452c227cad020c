"""A real S3-compatible HTTP server on 127.0.0.1 for the tests (moto's server mode), behind a small HTTP proxy
that logs every request and injects faults on demand: a 503 Slow Down answer, or a connection reset with no
answer. pyarrow's own S3 client talks to the proxy exactly as it would to a cloud endpoint."""

from __future__ import annotations

import http.client
import os
import socket
import struct
import threading
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "visionpad-test", "AWS_SECRET_ACCESS_KEY": "visionpad-test",
               "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}
HOP_HEADERS = {"connection", "keep-alive", "transfer-encoding", "expect", "proxy-connection", "te", "upgrade"}
SLOW_DOWN = (b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>SlowDown</Code>'
             b'<Message>Please reduce your request rate.</Message></Error>')


class FaultProxy:
    """Forwards to ``upstream`` (host, port). ``fail(method, path_contains, action, times)`` makes the next
    ``times`` matching requests end in ``action`` ('503' or 'reset') instead of reaching the server."""

    def __init__(self, upstream):
        self.upstream = upstream
        self.log: list[tuple[str, str, int]] = []  # (method, path, status; 0 = reset)
        self.rules: list[list] = []
        self.lock = threading.Lock()
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):
                pass

            def _body(self) -> bytes:
                if "chunked" in self.headers.get("Transfer-Encoding", "").lower():  # the SDK streams uploads
                    parts = []
                    while True:
                        size = int(self.rfile.readline().split(b";")[0].strip(), 16)
                        if size == 0:
                            while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                                pass  # trailers
                            return b"".join(parts)
                        parts.append(self.rfile.read(size))
                        self.rfile.readline()
                n = int(self.headers.get("Content-Length") or 0)
                return self.rfile.read(n) if n else b""

            def _any(self):
                body = self._body()
                action = proxy._take(self.command, self.path)
                if action == "reset":
                    proxy._record(self.command, self.path, 0)
                    self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    self.close_connection = True
                    self.connection.close()
                    return
                if action == "503":
                    proxy._record(self.command, self.path, 503)
                    self.send_response(503)
                    self.send_header("Content-Type", "application/xml")
                    self.send_header("Content-Length", str(len(SLOW_DOWN)))
                    self.end_headers()
                    self.wfile.write(SLOW_DOWN)
                    return
                conn = http.client.HTTPConnection(*proxy.upstream, timeout=60)
                headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP_HEADERS}
                conn.request(self.command, self.path, body=body, headers=headers)
                r = conn.getresponse()
                data = r.read()
                proxy._record(self.command, self.path, r.status)
                self.send_response(r.status)
                for k, v in r.getheaders():
                    if k.lower() not in HOP_HEADERS and k.lower() != "content-length":
                        self.send_header(k, v)
                # a HEAD answer keeps the object's length; every other answer is re-sent whole
                self.send_header("Content-Length", r.getheader("Content-Length", "0") if self.command == "HEAD"
                                 else str(len(data)))
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(data)
                conn.close()

            do_GET = do_PUT = do_POST = do_HEAD = do_DELETE = _any

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def fail(self, method: str, path_contains: str, action: str, times: int = 1) -> None:
        with self.lock:
            self.rules.append([method, path_contains, action, times])

    def _take(self, method, path):
        with self.lock:
            for r in self.rules:
                if r[3] > 0 and r[0] == method and r[1] in path:
                    r[3] -= 1
                    return r[2]
        return None

    def _record(self, method, path, status):
        with self.lock:
            self.log.append((method, path, status))

    def requests(self, method: str | None = None, path_contains: str = "") -> list[tuple[str, str, int]]:
        with self.lock:
            return [e for e in self.log if (method is None or e[0] == method) and path_contains in e[1]]

    def clear(self) -> None:
        with self.lock:
            self.log.clear()
            self.rules.clear()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@contextmanager
def s3_server(monkeypatch=None):
    """(endpoint URL of the proxy, FaultProxy) with moto serving behind it; credentials set in os.environ for
    the duration (pyarrow reads the usual AWS_* variables)."""
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)

    saved = {k: os.environ.get(k) for k in CREDENTIALS}
    os.environ.update(CREDENTIALS)
    moto = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    moto.start()
    proxy = FaultProxy(moto.get_host_and_port())
    try:
        yield f"http://127.0.0.1:{proxy.port}", proxy
    finally:
        proxy.close()
        moto.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def make_bucket(endpoint: str, bucket: str) -> None:
    import pyarrow.fs as pafs

    fs = pafs.S3FileSystem(endpoint_override=endpoint, allow_bucket_creation=True)
    fs.create_dir(bucket)
