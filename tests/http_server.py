"""A real HTTP server on 127.0.0.1 for download tests and benchmarks: serves a directory with Range support
(``bytes=START-`` and ``bytes=START-END``), counts bytes served per path, and can cut, corrupt,
refuse, trickle (a slow server) or never end (an endless body) transfers on request, corrupt the
next ranged answers for a path, behave like a server without Range support (``ignore_range``:
whole bodies, no ``Accept-Ranges``), or serve bytes of its choosing at any path (a hostile
mirror). With
``hf_repo`` set it also answers the Hugging Face Hub's ``/datasets/<repo>/resolve/<rev>/<path>``
routes with the headers ``huggingface_hub`` reads (X-Repo-Commit, ETag, Content-Length)."""

import hashlib
import json
import re
import threading
import time
from collections import defaultdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path


class FileServer:
    def __init__(self, root, hf_repo=None, revisions=("main",)):
        self.root = Path(root)
        self.hf_repo, self.revisions = hf_repo, set(revisions)
        self.bytes_served = defaultdict(int)
        self.requests = defaultdict(int)
        self.cut_after = {}       # path -> bytes to send before dropping the connection (once)
        self.corrupt = set()      # paths whose body gets one flipped byte
        self.status = {}          # path -> forced status code (e.g. 503)
        self.range_requests = []  # (path, first byte) of every Range request answered
        self.range_spans = []     # (path, first byte, end byte exclusive) of the same requests
        self.corrupt_ranges = {}  # path -> how many of the next ranged (206) answers get their first byte flipped
        self.ignore_range = False  # a server without Range support: whole bodies (200), no Accept-Ranges
        self.extra = {}           # path as requested -> bytes served there (paths outside the root included)
        self.trickle = {}         # path -> bytes per second (the body is sent that slowly)
        self.trickle_max_s = 10.0  # a trickled transfer is cut after this many seconds
        self.endless = set()      # paths answered with a body that never ends (no Content-Length)
        self.endless_max = 64 << 20  # ... up to this many bytes, then the connection is closed
        self.stats_route = None   # a path answered with the JSON of bytes_served (for a server in its own process)
        self.stopping = threading.Event()
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def _resolve(self):
                path = self.path.split("?", 1)[0]
                if server.hf_repo:
                    m = re.match(rf"^/datasets/{re.escape(server.hf_repo)}/resolve/([^/]+)/(.+)$", path)
                    if not m or m.group(1) not in server.revisions:
                        return None, None
                    return m.group(2), server.root / m.group(2)
                rel = path[1:] if path.startswith("/") else path
                target = (server.root / rel).resolve()
                inside = target == server.root.resolve() or server.root.resolve() in target.parents
                return rel, target if inside else None  # files outside the root only through ``extra``

            def _head_or_get(self, body):
                if server.stats_route and self.path == server.stats_route:
                    with server.lock:
                        data = json.dumps(dict(server.bytes_served)).encode()
                    self.send_response(200)
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data if body else b"")
                    return
                rel, path = self._resolve()
                with server.lock:
                    server.requests[rel] += 1
                forced = server.status.get(rel)
                if rel in server.endless and body and not forced:
                    return self._endless(rel)
                if rel in server.extra and not forced:
                    data = server.extra[rel]
                elif forced or path is None or not path.is_file():
                    code = forced or 404
                    self.send_response(code)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                else:
                    data = path.read_bytes()
                if rel in server.corrupt:
                    data = data[:-1] + bytes([data[-1] ^ 0xFF])
                start, end = 0, len(data)
                rng = None if server.ignore_range else self.headers.get("Range")
                if rng:
                    m = re.match(r"bytes=(\d+)-(\d*)$", rng)
                    start = int(m.group(1))
                    end = min(len(data), int(m.group(2)) + 1) if m.group(2) else len(data)
                    with server.lock:
                        server.range_requests.append((rel, start))
                        server.range_spans.append((rel, start, end))
                    if start >= len(data) or end <= start:
                        self.send_response(416)
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                        return
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{end - 1}/{len(data)}")
                else:
                    self.send_response(200)
                part = data[start:end]
                if rng:
                    with server.lock:
                        flip = server.corrupt_ranges.get(rel, 0) > 0
                        if flip:
                            server.corrupt_ranges[rel] -= 1
                    if flip:  # the first byte: a ranged read starts at a sample's first byte
                        part = bytes([part[0] ^ 0xFF]) + part[1:]
                self.send_header("Content-Length", str(len(part)))
                if not server.ignore_range:
                    self.send_header("Accept-Ranges", "bytes")
                if server.hf_repo:
                    self.send_header("X-Repo-Commit", hashlib.sha1(b"commit").hexdigest())
                    self.send_header("ETag", f'"{hashlib.sha256(data).hexdigest()}"')
                self.end_headers()
                if not body:
                    return
                if rel in server.trickle:
                    return self._trickle(rel, part, server.trickle[rel])
                cut = server.cut_after.pop(rel, None)
                if cut is not None:
                    with server.lock:
                        server.bytes_served[rel] += min(cut, len(part))
                    self.wfile.write(part[:cut])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                with server.lock:  # counted first: a client may finish reading before this thread goes on
                    server.bytes_served[rel] += len(part)
                self.wfile.write(part)

            def _trickle(self, rel, part, rate):
                """Send ``part`` at ``rate`` bytes/s in small pieces; cut after ``trickle_max_s``."""
                piece = max(1, int(rate) // 10)
                start = time.monotonic()
                try:
                    for i in range(0, len(part), piece):
                        if server.stopping.is_set() or time.monotonic() - start > server.trickle_max_s:
                            break
                        with server.lock:
                            server.bytes_served[rel] += len(part[i:i + piece])
                        self.wfile.write(part[i:i + piece])
                        self.wfile.flush()
                        time.sleep(piece / rate)
                except (BrokenPipeError, ConnectionResetError):
                    pass
                self.close_connection = True

            def _endless(self, rel):
                """A 200 answer without Content-Length whose body goes on (up to ``endless_max``)."""
                self.send_response(200)
                self.end_headers()
                block = b"{" + b" " * 65535
                sent = 0
                try:
                    while sent < server.endless_max and not server.stopping.is_set():
                        self.wfile.write(block)
                        sent += len(block)
                except (BrokenPipeError, ConnectionResetError):
                    pass
                with server.lock:
                    server.bytes_served[rel] += sent
                self.close_connection = True

            def do_GET(self):
                self._head_or_get(True)

            def do_HEAD(self):
                self._head_or_get(False)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stopping.set()
        self.httpd.shutdown()
        self.httpd.server_close()


if __name__ == "__main__":  # serve a directory from its own process: python tests/http_server.py DIR
    import sys                # (GET /_stats answers with the bytes served per path, as JSON)
    import time

    server = FileServer(sys.argv[1])
    server.stats_route = "/_stats"
    with server as srv:
        print(srv.url, flush=True)
        while True:
            time.sleep(3600)
