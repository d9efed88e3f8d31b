"""Headless Chromium over the DevTools protocol: open a local page with the network off, collect its JavaScript
errors and the URLs it requested, evaluate expressions, take screenshots.

For the viewer's tests, its frame-rate benchmark and the README picture. Needs Debian's ``chromium`` (or
``$VG3S_CHROMIUM``) and the ``websocket-client`` package (``vg3s[viz]``). WebGL runs on SwiftShader, Chromium's
software rasteriser (``--enable-unsafe-swiftshader``: the machines this runs on have no GPU).
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["find_chromium", "Chromium", "BrowserError"]

_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
          "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
          "--disable-sync", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
          # every host name resolves to nothing: a page that tries the network fails to, and the test sees it
          "--host-resolver-rules=MAP * ~NOTFOUND", "--remote-debugging-port=0")


class BrowserError(RuntimeError):
    """Chromium did not start, or a page did not answer."""


def find_chromium() -> str | None:
    """The Chromium executable: ``$VG3S_CHROMIUM``, else ``chromium`` / ``chromium-browser`` / ``google-chrome``
    on ``PATH``; ``None`` when there is none."""
    env = os.environ.get("VG3S_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


class Chromium:
    """One headless Chromium with one page; use as a context manager.

    Attributes:
        errors: JavaScript exceptions and ``console.error`` messages, in order.
        requests: every URL the page requested (its own ``file://`` one included), each cut to 200 characters.
    """

    def __init__(self, width: int = 1280, height: int = 800, executable: str | None = None,
                 timeout: float = 60.0) -> None:
        import websocket  # websocket-client

        exe = executable or find_chromium()
        if exe is None:
            raise BrowserError("no Chromium found: apt-get install chromium, or set VG3S_CHROMIUM")
        self.timeout = timeout
        self.errors: list[str] = []
        self.requests: list[str] = []
        self._profile = tempfile.mkdtemp(prefix="vg3s-chromium-")
        self._proc = subprocess.Popen([exe, *_FLAGS, f"--user-data-dir={self._profile}",
                                       f"--window-size={width},{height}", "about:blank"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            url = self._devtools_url()
            self._ws = websocket.create_connection(url, timeout=timeout, suppress_origin=True)
            self._id = 0
            target = self._call("Target.createTarget", {"url": "about:blank"})["targetId"]
            self._session = self._call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            for method in ("Page.enable", "Runtime.enable", "Network.enable"):
                self._call(method, session=True)
            self._call("Emulation.setDeviceMetricsOverride", {"width": width, "height": height,
                                                              "deviceScaleFactor": 1, "mobile": False}, session=True)
        except BaseException:
            self.close()
            raise

    def _devtools_url(self) -> str:
        deadline = time.monotonic() + self.timeout
        lines = []
        while time.monotonic() < deadline:
            line = self._proc.stderr.readline()
            if not line and self._proc.poll() is not None:
                break
            lines.append(line)
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m:
                return m.group(1)
        raise BrowserError("Chromium did not start: " + "".join(lines[-20:]).strip())

    # ------------------------------------------------------------------ protocol
    def _call(self, method: str, params: dict | None = None, session: bool = False) -> dict:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self._session
        self._ws.send(json.dumps(msg))
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            reply = json.loads(self._ws.recv())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})
            self._event(reply)
        raise BrowserError(f"{method}: no answer in {self.timeout} s")

    def _event(self, msg: dict) -> None:
        method, p = msg.get("method"), msg.get("params", {})
        if method == "Runtime.exceptionThrown":
            d = p["exceptionDetails"]
            self.errors.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
        elif method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            self.errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
        elif method == "Network.requestWillBeSent":
            self.requests.append(p["request"]["url"][:200])  # data: URLs can be megabytes

    # ------------------------------------------------------------------ page
    def open(self, path: str | Path, ready: str = "document.readyState === 'complete'") -> None:
        """Load a local file and wait until the JavaScript expression ``ready`` is true."""
        self._call("Page.navigate", {"url": Path(path).resolve().as_uri()}, session=True)
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self.evaluate(f"Boolean({ready})"):
                return
            if self.errors:  # the page failed: its errors say why, waiting longer would not help
                raise BrowserError(f"{path}: " + "; ".join(self.errors))
            time.sleep(0.1)
        raise BrowserError(f"{path}: not ready ({ready}) after {self.timeout} s; errors: {self.errors}")

    def evaluate(self, expression: str, await_promise: bool = False) -> Any:
        """The value of a JavaScript expression on the page (a promise's with ``await_promise``)."""
        r = self._call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                            "awaitPromise": await_promise}, session=True)
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            raise BrowserError(d.get("exception", {}).get("description") or d.get("text", "evaluation failed"))
        return r["result"].get("value")

    def screenshot(self) -> bytes:
        """A PNG of the page's viewport."""
        return base64.b64decode(self._call("Page.captureScreenshot", {"format": "png"}, session=True)["data"])

    def close(self) -> None:
        ws = getattr(self, "_ws", None)
        if ws is not None:
            ws.close()
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
