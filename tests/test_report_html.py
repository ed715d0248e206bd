"""report.html opens in a real browser: headless Chromium (Debian's ``chromium``) via the DevTools
protocol over a pipe (stdlib only). Every image must decode and the page must log no error.

Chromium is required: CI installs it, and a missing browser fails these tests rather than
skipping them.
"""

from __future__ import annotations

import fcntl
import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest
from test_report import evaluate_examples

from kittiodom.app.cli import main

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-extensions", "--remote-debugging-pipe",
]

_CHECK_IMAGES = """
Promise.all([...document.images].map(img => img.decode().then(() => null, () => img.alt || img.src.slice(0, 40))))
  .then(failed => JSON.stringify({
      images: document.images.length,
      widths: [...document.images].map(img => img.naturalWidth),
      failed: failed.filter(x => x !== null),
      tables: document.querySelectorAll('table').length,
      headings: [...document.querySelectorAll('h2')].map(h => h.textContent),
      text: document.body.innerText.slice(0, 200000),
  }))
"""


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is not installed (apt-get install -y chromium); the HTML report test needs it")
    return exe


class DevTools:
    """A minimal Chrome DevTools Protocol client over ``--remote-debugging-pipe`` (fds 3 and 4)."""

    def __init__(self, exe: str):
        self._to_child_r, self._to_child_w = os.pipe()
        self._from_child_r, self._from_child_w = os.pipe()
        self.profile = tempfile.mkdtemp(prefix="kittiodom-chromium-")
        to_r, from_w = self._to_child_r, self._from_child_w

        def remap():  # in the child: the browser reads commands on fd 3 and writes replies on fd 4
            # copy both above 10 first, so that neither is clobbered and both lose close-on-exec
            high_r, high_w = fcntl.fcntl(to_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_w, fcntl.F_DUPFD, 10)
            os.dup2(high_r, 3)
            os.dup2(high_w, 4)

        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            preexec_fn=remap, close_fds=False,
        )
        os.close(self._to_child_r)
        os.close(self._from_child_w)
        self._writer = os.fdopen(self._to_child_w, "wb", buffering=0)
        self._messages: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._next_id = 0
        self.events: list[dict] = []

    def _read(self) -> None:
        buf = b""
        with os.fdopen(self._from_child_r, "rb", buffering=0) as f:
            while chunk := f.read(65536):
                buf += chunk
                while b"\0" in buf:
                    msg, buf = buf.split(b"\0", 1)
                    self._messages.put(json.loads(msg))

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 60) -> dict:
        self._next_id += 1
        msg = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self._writer.write(json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            try:
                reply = self._messages.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(f"chromium did not answer {method} within {timeout} s "
                                     f"(exit code {self.proc.poll()})") from None
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            self.events.append(reply)

    def wait_event(self, method: str, timeout: float = 60) -> dict:
        for e in self.events:
            if e.get("method") == method:
                return e
        deadline = time.monotonic() + timeout
        while True:
            e = self._messages.get(timeout=max(deadline - time.monotonic(), 0.01))
            self.events.append(e)
            if e.get("method") == method:
                return e

    def drain(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                self.events.append(self._messages.get(timeout=left))
            except queue.Empty:
                return

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=10)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._writer.close()
        shutil.rmtree(self.profile, ignore_errors=True)


def render(page: Path) -> tuple[dict, list[str]]:
    """Open ``page`` in headless Chromium; the page's image/table summary and its console errors."""
    cdp = DevTools(chromium())
    try:
        target = cdp.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = cdp.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            cdp.send(f"{domain}.enable", session=session)
        cdp.send("Page.navigate", {"url": page.resolve().as_uri()}, session=session)
        cdp.wait_event("Page.loadEventFired")
        result = cdp.send("Runtime.evaluate", {"expression": _CHECK_IMAGES, "awaitPromise": True,
                                                "returnByValue": True}, session=session)
        cdp.drain(0.5)
    finally:
        cdp.close()
    errors = []
    for e in cdp.events:
        method, params = e.get("method"), e.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            errors.append("console: " + " ".join(str(a.get("value", a.get("description"))) for a in params["args"]))
        elif method == "Runtime.exceptionThrown":
            errors.append("exception: " + params["exceptionDetails"].get("text", ""))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            errors.append("log: " + params["entry"].get("text", ""))
    if "exceptionDetails" in result:
        raise AssertionError(f"page check script failed: {result['exceptionDetails']}")
    return json.loads(result["result"]["value"]), errors


def test_browser_check_detects_broken_pages(tmp_path):
    """The harness itself can fail: a broken image and a console error are both reported."""
    page = tmp_path / "broken.html"
    page.write_text(
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>x</title></head><body>"
        "<img alt='bad' src='data:image/png;base64,AAAA'><script>console.error('boom')</script></body></html>"
    )
    summary, errors = render(page)
    assert summary["failed"] == ["bad"]
    assert summary["widths"] == [0]
    assert any("boom" in e for e in errors)
    # the report's own policy: any fetch from the network is blocked and logged as an error
    page.write_text(
        "<!DOCTYPE html><html><head><meta charset='utf-8'><meta http-equiv='Content-Security-Policy' "
        "content=\"default-src 'none'; img-src data:\"><title>x</title></head><body>"
        "<img alt='remote' src='http://127.0.0.1:9/x.png'></body></html>"
    )
    summary, errors = render(page)
    assert summary["failed"] == ["remote"] and any("Content Security Policy" in e for e in errors)


def test_report_html_renders_in_chromium(tmp_path):
    results = evaluate_examples(tmp_path / "eval")
    out = tmp_path / "report"
    assert main(["report", str(results), "--out", str(out), "--literature", "paper", "--title", "Browser check"]) == 0
    html = out / "report.html"
    # self-contained: nothing but data: URIs, and a policy that forbids any fetch
    text = html.read_text()
    assert "src=\"plots/" not in text and "http://" not in text.split("<body>")[0]
    # viewable without the folder around it: move the page alone elsewhere
    alone = tmp_path / "alone" / "report.html"
    alone.parent.mkdir()
    shutil.copy(html, alone)
    summary, errors = render(alone)
    assert errors == []
    assert summary["images"] >= 6  # trajectories, drift curves and histograms of 09 and 10
    assert summary["failed"] == [] and all(w > 0 for w in summary["widths"])
    assert summary["tables"] >= 3
    for heading in ("Drift per sequence", "Trajectories", "Drift curves", "Provenance"):
        assert any(h.startswith(heading) for h in summary["headings"]), heading
    assert "file-example_1" in summary["text"] and "DeepLO [quoted]" in summary["text"]
