"""``colmask review``: the gallery's order, and the page itself in headless Chromium.

Two browser tests. One opens ``review.html?selftest=1``: the page's own script checks that
every <img> decoded (naturalWidth > 0), presses the navigation keys through its keydown
handler and writes what happened into ``<pre id="selftest">``, which ``--dump-dom`` prints.
The other drives Chromium over the DevTools protocol (``--remote-debugging-pipe``) and sends
real key presses (``Input.dispatchKeyEvent``), as a user's keyboard would.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import subprocess
import time

import cv2
import numpy as np
import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.files import write_json
from colmask.io.mask_files import CAMERA_MASK, write_mask
from colmask.reports.review import collect, render, write

H, W = 60, 80


@pytest.fixture
def reviewed(tmp_path):
    """Five frames: f1 abstained, f3 rejected as too large, f2 warned, f0 and f4 plain with
    occluders of growing size (f4 larger)."""
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    border = np.ones((H, W), bool)
    border[:3] = False
    write_mask(masks / CAMERA_MASK, border)
    boxes = {0: 4, 1: 0, 2: 2, 3: 1, 4: 9}
    for i, rows in boxes.items():
        rgb = np.random.default_rng(i).integers(0, 255, (H, W, 3), np.uint8)
        cv2.imwrite(str(images / f"f{i}.jpg"), rgb)
        valid = border.copy()
        valid[10 : 10 + 3 * rows, 10:40] = False
        write_mask(masks / f"f{i}.jpg.png", valid)
    write_json(masks / "prompts.json", {"segmenter": "geometry", "images": [
        {"image": "f0.jpg", "screening": "accepted", "warnings": [], "scene_explained": 0.9},
        {"image": "f1.jpg", "screening": "accepted", "warnings": ["abstained"],
         "abstained": "motion_model_unfit: scene explains 0.41 of textured pixels"},
        {"image": "f2.jpg", "screening": "accepted", "warnings": ["mask_propagated"]},
        {"image": "f3.jpg", "screening": "too_large", "warnings": []},
        {"image": "f4.jpg", "screening": "empty"},
    ]})
    write_json(masks / "masks_report.json", {
        "segmenter": "geometry", "format": "colmap", "warnings": {"abstained": 1},
        "abstained": ["f1.jpg"],
    })
    return images, masks


def test_worst_first_and_occluder_share(reviewed):
    images, masks = reviewed
    items, report = collect(masks, images)
    assert [it.name for it in items] == ["f1.jpg", "f3.jpg", "f2.jpg", "f4.jpg", "f0.jpg"]
    share = {it.name: it.occluder_share for it in items}
    assert share["f4.jpg"] == pytest.approx(27 * 30 / (H * W))  # the border is not counted
    assert share["f1.jpg"] == 0.0
    assert items[0].abstained.startswith("motion_model_unfit")
    assert report["abstained"] == ["f1.jpg"]
    assert all(it.data_uri.startswith("data:image/jpeg;base64,") for it in items)


def test_page_names_the_verdicts_and_refuses_to_overwrite(reviewed, tmp_path):
    images, masks = reviewed
    out = write(masks, images, tmp_path / "review.html")
    page = out.read_text()
    assert "abstained: motion_model_unfit" in page and "screening: too_large" in page
    assert "scene explained 0.90" in page and "warnings: mask_propagated" in page
    assert "src=\"file:" not in page and "http" not in page  # self-contained
    with pytest.raises(ColmaskError, match="--overwrite"):
        write(masks, images, out)
    assert main(["review", str(masks), "--images", str(images), "-o", str(out),
                 "--overwrite"]) == 0


def test_a_missing_mask_is_one_line(reviewed, tmp_path, capsys):
    images, masks = reviewed
    (masks / "f2.jpg.png").unlink()
    assert main(["review", str(masks), "--images", str(images), "-o",
                 str(tmp_path / "r.html")]) == 2
    assert "no mask" in capsys.readouterr().err


def _browser():
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("chromium not installed (.ci/run installs it)")
    return browser


def _selftest(page, tmp_path):
    browser = _browser()
    result = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu",
         f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
         "--dump-dom", f"{page.as_uri()}?selftest=1"],
        capture_output=True, text=True, timeout=60,
    )
    match = re.search(r'<pre id="selftest">([^<]*)</pre>', result.stdout)
    assert match and match.group(1), f"no self-test result; stderr: {result.stderr[-500:]}"
    return json.loads(match.group(1))


def test_page_in_headless_chromium(reviewed, tmp_path):
    images, masks = reviewed
    page = write(masks, images, tmp_path / "review.html")
    state = _selftest(page, tmp_path)
    assert state["images"] == 5 and state["loaded"] == 5
    # right, j, left, k, j from the first item; Enter zooms the selected one
    assert state["trail"] == [0, 1, 2, 1, 0, 1]
    assert state["zoomed"] is True
    assert state["names"] == ["f1.jpg", "f3.jpg", "f2.jpg", "f4.jpg", "f0.jpg"]


def test_chromium_sees_a_broken_image(reviewed, tmp_path):
    """The load check can fail: an undecodable data URI counts as not loaded."""
    images, masks = reviewed
    items, report = collect(masks, images)
    items[2].data_uri = "data:image/jpeg;base64,AAAA"
    page = tmp_path / "broken.html"
    page.write_text(render(items, report, title="broken"))
    state = _selftest(page, tmp_path)
    assert state["images"] == 5 and state["loaded"] == 4


class DevTools:
    """Headless Chromium on ``--remote-debugging-pipe``: NUL-terminated JSON messages, commands
    on the child's fd 3, replies and events on its fd 4."""

    def __init__(self, browser, profile):
        def high(fd):  # away from 3 and 4, which the child's redirections take
            new = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
            os.close(fd)
            return new

        cmd_r, self.cmd_w = (high(fd) for fd in os.pipe())
        self.out_r, out_w = (high(fd) for fd in os.pipe())
        args = [browser, "--headless", "--no-sandbox", "--disable-gpu",
                "--remote-debugging-pipe", f"--user-data-dir={profile}", "about:blank"]
        self.proc = subprocess.Popen(
            ["bash", "-c", f'exec "$@" 3<&{cmd_r} 4>&{out_w} {cmd_r}<&- {out_w}>&-', "sh", *args],
            pass_fds=(cmd_r, out_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(cmd_r)
        os.close(out_w)
        self.buffer, self.last_id, self.session = b"", 0, None

    def _receive(self, wanted, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while b"\0" in self.buffer:
                raw, self.buffer = self.buffer.split(b"\0", 1)
                message = json.loads(raw)
                if wanted(message):
                    return message
            chunk = os.read(self.out_r, 1 << 16)
            if not chunk:
                raise RuntimeError(f"chromium closed the pipe (exit {self.proc.poll()})")
            self.buffer += chunk
        raise TimeoutError("no answer from chromium")

    def call(self, method, **params):
        self.last_id += 1
        message = {"id": self.last_id, "method": method, "params": params}
        if self.session and not method.startswith(("Target.", "Browser.")):
            message["sessionId"] = self.session
        os.write(self.cmd_w, json.dumps(message).encode() + b"\0")
        reply = self._receive(lambda m, i=self.last_id: m.get("id") == i)
        assert "error" not in reply, reply
        return reply["result"]

    def open(self, url):
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)[
            "sessionId"]
        self.call("Page.enable")
        self.call("Page.navigate", url=url)
        self._receive(lambda m: m.get("method") == "Page.loadEventFired")

    def evaluate(self, expression):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)[
            "result"]["value"]

    def press(self, key, code, key_code):
        text = {"text": key} if len(key) == 1 else {"text": "\r"} if key == "Enter" else {}
        self.call("Input.dispatchKeyEvent", type="keyDown", key=key, code=code,
                  windowsVirtualKeyCode=key_code, **text)
        self.call("Input.dispatchKeyEvent", type="keyUp", key=key, code=code,
                  windowsVirtualKeyCode=key_code)

    def close(self):
        try:
            self.call("Browser.close")
            self.proc.wait(10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            os.close(self.cmd_w)
            os.close(self.out_r)


def test_real_key_presses_move_and_zoom(reviewed, tmp_path):
    images, masks = reviewed
    page = write(masks, images, tmp_path / "review.html")
    chrome = DevTools(_browser(), tmp_path / "profile")
    try:
        chrome.open(page.as_uri())
        selected = "Number(document.body.dataset.selected)"
        assert chrome.evaluate(selected) == 0
        trail = []
        for key, code, key_code in [("ArrowRight", "ArrowRight", 39), ("j", "KeyJ", 74),
                                    ("j", "KeyJ", 74), ("ArrowLeft", "ArrowLeft", 37),
                                    ("k", "KeyK", 75)]:
            chrome.press(key, code, key_code)
            trail.append(chrome.evaluate(selected))
        assert trail == [1, 2, 3, 2, 1]
        zoomed = "document.querySelector('figure.selected').classList.contains('zoomed')"
        chrome.press("Enter", "Enter", 13)
        assert chrome.evaluate(zoomed) is True
        chrome.press("ArrowRight", "ArrowRight", 39)  # the zoom follows the selection
        assert chrome.evaluate(selected) == 2 and chrome.evaluate(zoomed) is True
        chrome.press("Escape", "Escape", 27)
        assert chrome.evaluate(zoomed) is False
        loaded = "Array.from(document.images).filter(i => i.complete && i.naturalWidth > 0)"
        assert chrome.evaluate(f"{loaded}.length") == 5
    finally:
        chrome.close()
