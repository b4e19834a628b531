"""The 3-D replay renders in a real browser (headless Chromium), framed so
that a person sees the robots."""

import base64
import json
import os
import select
import shutil
import subprocess
import time

import matplotlib.image
import numpy as np
import pytest

from bearing_formation.diagrams.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# In CI (.ci/run installs Chromium) the replay test runs, never skips.
NO_CHROMIUM = CHROMIUM is None and os.environ.get("CI") != "true"


class _DevTools:
    """Chromium's DevTools protocol over --remote-debugging-pipe: Chromium
    reads commands on its fd 3 and writes replies on its fd 4, each a JSON
    text ended by a NUL byte."""

    def __init__(self, chromium, profile, width, height, log):
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        flags = ["--headless", "--no-sandbox", "--disable-gpu",
                 "--disable-background-networking",
                 "--disable-component-update", "--no-first-run",
                 "--disable-sync", "--disable-quic",
                 # Software WebGL, which Chromium asks to opt in to.
                 "--enable-unsafe-swiftshader",
                 f"--user-data-dir={profile}",
                 f"--window-size={width},{height}",
                 "--remote-debugging-pipe", "about:blank"]
        # The shell puts the two pipe ends at the fds Chromium expects
        # (by path: dash's `3<&N` takes no N above 9).
        with log.open("wb") as stderr:
            self._process = subprocess.Popen(
                ["sh", "-c", f'exec "$0" "$@" 3</dev/fd/{to_browser_r} '
                 f'4>/dev/fd/{from_browser_w}', chromium, *flags],
                pass_fds=(to_browser_r, from_browser_w),
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                stderr=stderr)
        self._log = log
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._next_id = 0
        self.session = None

    def call(self, method, deadline, **params):
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if self.session is not None:
            message["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def _read(self, deadline):
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [],
                                              [], left)[0]:
                raise TimeoutError("Chromium did not answer in time; "
                                   + self._log_tail())
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed its DevTools pipe; "
                                   + self._log_tail())
            self._buffer += chunk
        text, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(text)

    def _log_tail(self):
        lines = self._log.read_text(errors="replace").splitlines()
        return "its log ends:\n" + "\n".join(lines[-10:])

    def close(self):
        try:
            self._process.kill()
        finally:
            self._process.wait()
            os.close(self._to_browser)
            os.close(self._from_browser)


def _screenshot(html, png, tmp_path, width=1280, height=900, timeout=120):
    """The replay's last frame as Chromium draws it in a width x height
    window, read back as an RGB array.

    Driven over DevTools rather than `--screenshot`: with
    `--virtual-time-budget` Chromium 156.0.8078.149 hung on this page in 9
    of 16 runs (budgets of 1 to 10 s; a plain page never), and without it
    the shot catches the replay at whatever moment it has reached. Here
    the test waits for the recording, pauses it and seeks to its end."""
    deadline = time.monotonic() + timeout
    browser = _DevTools(CHROMIUM, tmp_path / "profile", width, height,
                        tmp_path / "chromium.log")
    try:
        target = browser.call("Target.createTarget", deadline,
                              url="about:blank")["targetId"]
        browser.session = browser.call("Target.attachToTarget", deadline,
                                       targetId=target,
                                       flatten=True)["sessionId"]
        browser.call("Emulation.setDeviceMetricsOverride", deadline,
                     width=width, height=height, deviceScaleFactor=1,
                     mobile=False)
        browser.call("Page.navigate", deadline, url=f"file://{html}")

        def evaluate(expression):
            return browser.call("Runtime.evaluate", deadline,
                                expression=expression, awaitPromise=True,
                                returnByValue=True)["result"].get("value")

        while not evaluate("typeof viewer !== 'undefined' && "
                           "viewer.animator.duration > 0"):
            if time.monotonic() > deadline:
                raise TimeoutError("the replay never loaded its animation")
            time.sleep(0.1)
        # The recording's other commands (camera, target) come in fetches
        # of their own: give them a moment, then show the last frame.
        evaluate("new Promise(r => setTimeout(r, 500))")
        evaluate("viewer.animator.pause(); "
                 "viewer.animator.seek(viewer.animator.duration); "
                 "new Promise(r => requestAnimationFrame("
                 "() => requestAnimationFrame(() => r(true))))")
        data = browser.call("Page.captureScreenshot", deadline,
                            format="png")["data"]
    finally:
        browser.close()
    png.write_bytes(base64.b64decode(data))
    return matplotlib.image.imread(str(png))[..., :3]


def _colour_masks(rgb):
    """Pixels of the agents' colours (animation.COLOURS, shaded): the blue
    leader, the orange follower and the green unicycle (the bearing rods
    are magenta)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    ratio = g / np.maximum(r, 1e-3)
    return {"blue": (b > r + 0.25) & (b > g + 0.1),
            "orange": (r > 0.5) & (ratio > 0.4) & (ratio < 0.8)
            & (g > b + 0.2),
            "green": (g > r + 0.2) & (g > b + 0.2)}


@pytest.mark.skipif(NO_CHROMIUM, reason="needs Debian's chromium (.ci/run "
                    "installs it; with CI=true this test fails instead)")
def test_replay_shows_every_robot_large_in_a_1280_by_900_window(tmp_path):
    assert CHROMIUM is not None, "CI=true and no chromium: install it"
    out = tmp_path / "run"
    assert main(["run", "team", "--duration", "0.5", "--out", str(out),
                 "--no-plots", "--animate", "--quiet"]) == 0
    html = out / "animation.html"
    text = html.read_text()
    assert "<html" in text.lower() and len(text) > 100000
    rgb = _screenshot(html, tmp_path / "shot.png", tmp_path)
    masks = _colour_masks(rgb)
    centres = {}
    for colour, mask in masks.items():
        # A robot a person sees: hundreds of pixels, not a few.
        assert np.count_nonzero(mask) > 400, (colour, mask.sum())
        ys, xs = np.nonzero(mask)
        centres[colour] = np.array([np.median(xs), np.median(ys)])
    # The two quadrotors (0.15 m apart) are told apart: their bodies'
    # colours sit at least 20 pixels apart.
    assert np.linalg.norm(centres["blue"] - centres["orange"]) > 20


def test_animate_is_refused_for_kinematic_formations(tmp_path, capsys):
    assert main(["run", "bearing-leaderless", "--duration", "0.5", "--out",
                 str(tmp_path), "--no-plots", "--animate", "--quiet"]) == 2
    assert "--animate" in capsys.readouterr().err
