"""A loopback HTTP server for the weights-download tests: plain files and the Hugging Face endpoints.

127.0.0.1 only, one daemon thread per request, every socket with a timeout; stopped by the fixture.
Plain files: ``GET /PATH`` (``Range: bytes=N-`` answered with 206). Hugging Face: ``HEAD`` / ``GET
/ORG/REPO/resolve/REVISION/FILE`` with the headers ``hf_hub_download`` reads (``X-Repo-Commit``, ``ETag`` /
``X-Linked-Etag`` = the sha256 of an LFS file, ``X-Linked-Size``, ``Content-Length``) and the error codes it
maps (``X-Error-Code``: ``GatedRepo``, ``RepoNotFound``, ``EntryNotFound``), and ``GET
/api/models/ORG/REPO/tree/REVISION`` (the file list).
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

COMMIT = "0123456789abcdef0123456789abcdef01234567"


@dataclass
class Behaviour:
    """What the server does (tests change it between requests)."""

    files: dict[str, bytes] = field(default_factory=dict)  # plain path -> content
    hf: dict[tuple[str, str], bytes] = field(default_factory=dict)  # (repo, file) -> content
    gated: set[str] = field(default_factory=set)  # repos answered 403 GatedRepo
    status: dict[str, int] = field(default_factory=dict)  # path -> forced status
    cut_once: set[str] = field(default_factory=set)  # paths whose next GET stops half-way
    cut_always: set[str] = field(default_factory=set)  # paths whose GETs send headers and no body
    wrong_etag: set[tuple[str, str]] = field(default_factory=set)  # HF files announced with another sha256
    delay_s: float = 0.0  # per 4 KiB chunk of a body
    gets: list[tuple[str, str | None]] = field(default_factory=list)  # (path, Range header) of every GET


class _Handler(BaseHTTPRequestHandler):
    timeout = 10
    behaviour: Behaviour

    def log_message(self, *args: object) -> None:  # keep the test output clean
        pass

    def _send(self, code: int, headers: dict[str, str], body: bytes = b"") -> None:
        self.send_response(code)
        for k, v in headers.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD" and body:
            self.wfile.write(body)

    def _hf(self, path: str) -> tuple[int, dict[str, str], bytes] | None:
        parts = path.strip("/").split("/")
        if len(parts) >= 5 and parts[2] == "resolve":
            repo, file = "/".join(parts[:2]), "/".join(parts[4:])
            b = self.behaviour
            if repo in b.gated:
                return 403, {"X-Error-Code": "GatedRepo", "X-Error-Message": "gated"}, b""
            if not any(r == repo for r, _ in b.hf):
                return 404, {"X-Error-Code": "RepoNotFound"}, b""
            if (repo, file) not in b.hf:
                return 404, {"X-Error-Code": "EntryNotFound", "X-Repo-Commit": COMMIT}, b""
            data = b.hf[(repo, file)]
            sha = hashlib.sha256(b"other" if (repo, file) in b.wrong_etag else data).hexdigest()
            return 200, {"X-Repo-Commit": COMMIT, "ETag": f'"{sha}"', "X-Linked-Etag": f'"{sha}"',
                         "X-Linked-Size": str(len(data))}, data
        if len(parts) >= 6 and parts[:2] == ["api", "models"] and parts[4] == "tree":
            repo = "/".join(parts[2:4])
            listing = [{"type": "file", "path": f, "size": len(d), "oid": "0" * 40}
                       for (r, f), d in self.behaviour.hf.items() if r == repo]
            return 200, {"Content-Type": "application/json"}, json.dumps(listing).encode()
        return None

    def _answer(self) -> None:
        path = self.path.split("?")[0]
        b = self.behaviour
        if self.command == "GET":
            b.gets.append((path, self.headers.get("Range")))
        if path in b.status:
            self._send(b.status[path], {"Content-Length": "0"})
            return
        hf = self._hf(path)
        if hf is not None:
            code, headers, data = hf
        elif path in b.files:
            code, headers, data = 200, {}, b.files[path]
        else:
            self._send(404, {"Content-Length": "0"})
            return
        if code != 200:
            self._send(code, {**headers, "Content-Length": "0"})
            return
        start = 0
        rng = self.headers.get("Range")
        if rng and rng.startswith("bytes=") and self.command == "GET":
            start = int(rng[len("bytes="):].split("-")[0])
            code = 206
            headers["Content-Range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
        body = data[start:]
        headers["Content-Length"] = str(len(body))
        headers["Accept-Ranges"] = "bytes"
        self.send_response(code)
        for k, v in headers.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command == "HEAD":
            return
        if path in b.cut_always:
            self.close_connection = True
            return
        if path in b.cut_once:
            b.cut_once.discard(path)
            self.wfile.write(body[: len(body) // 2])
            self.wfile.flush()
            self.close_connection = True
            return
        for i in range(0, len(body), 4096):
            self.wfile.write(body[i:i + 4096])
            if b.delay_s:
                time.sleep(b.delay_s)

    do_GET = _answer
    do_HEAD = _answer


class LoopbackServer:
    """``with LoopbackServer() as srv: srv.url`` -- the server runs in a daemon thread until the block ends."""

    def __init__(self) -> None:
        self.behaviour = Behaviour()
        handler = type("Handler", (_Handler,), {"behaviour": self.behaviour})
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    def __enter__(self) -> LoopbackServer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)

    def gets(self, path: str) -> list[str | None]:
        """The ``Range`` headers of the GETs of ``path`` so far (``None``: the whole file)."""
        return [r for p, r in self.behaviour.gets if p == path]
