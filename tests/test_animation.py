"""The 3-D replay renders in a real browser (headless Chromium)."""

import shutil
import subprocess

import matplotlib.image
import numpy as np
import pytest

from bearing_formation.diagrams.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _screenshot(html, png, tmp_path):
    subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", "--disable-component-update",
         "--no-first-run", "--disable-sync", "--disable-quic",
         f"--user-data-dir={tmp_path / 'profile'}", "--window-size=800,600",
         "--virtual-time-budget=10000", f"--screenshot={png}",
         f"file://{html}"],
        check=True, capture_output=True, timeout=120)
    return matplotlib.image.imread(str(png))


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium "
                    "(.ci/run installs it)")
def test_animation_renders_the_agents_in_chromium(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "uav-2ugv", "--duration", "0.5", "--out", str(out),
                 "--no-plots", "--animate", "--quiet"]) == 0
    html = out / "animation.html"
    text = html.read_text()
    assert "<html" in text.lower() and len(text) > 100000
    image = _screenshot(html, tmp_path / "shot.png", tmp_path)
    rgb = image[..., :3]
    # Not a blank page: a lit 3-D scene with the agents' colours in it.
    assert rgb.std() > 0.02
    saturation = rgb.max(axis=2) - rgb.min(axis=2)
    assert np.count_nonzero(saturation > 0.3) > 50


def test_animate_is_refused_for_kinematic_formations(tmp_path, capsys):
    assert main(["run", "bearing-leaderless", "--duration", "0.5", "--out",
                 str(tmp_path), "--no-plots", "--animate", "--quiet"]) == 2
    assert "--animate" in capsys.readouterr().err
