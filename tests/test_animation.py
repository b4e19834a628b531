"""The 3-D replay renders in a real browser (headless Chromium), framed so
that a person sees the robots."""

import os
import shutil
import subprocess

import matplotlib.image
import numpy as np
import pytest

from bearing_formation.diagrams.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# In CI (.ci/run installs Chromium) the replay test runs, never skips.
NO_CHROMIUM = CHROMIUM is None and os.environ.get("CI") != "true"


def _screenshot(html, png, tmp_path):
    subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", "--disable-component-update",
         "--no-first-run", "--disable-sync", "--disable-quic",
         f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,900",
         "--virtual-time-budget=10000", f"--screenshot={png}",
         f"file://{html}"],
        check=True, capture_output=True, timeout=240)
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
