"""`gvf view --web` opened in a real browser: headless Chromium (Debian's, with its software rasteriser) driven by
Playwright loads the served viewer, connects to the recording, draws the episode's camera frames in the blueprint's
layout, and logs no errors to the console. The machine is offline, so requests to other hosts (Rerun's telemetry,
web fonts, the examples manifest) are refused at once and the errors they cause are told apart from the viewer's own.
"""

from __future__ import annotations

import re
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

from conftest import GVF
from gvf_data.dataset import IMAGE_KEY, open_dataset

CHROMIUM = Path("/usr/bin/chromium")
LOCAL = {"localhost", "127.0.0.1"}
# What a refused request to another host prints (and nothing else may be an error)
OFFLINE = re.compile(r"Failed to load resource: net::ERR_FAILED|TypeError: Failed to fetch|Failed to load examples")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def table_colour(root: Path, episode: int) -> np.ndarray:
    """The episode's last camera frame's median colour (the table's): the viewer shows that frame when it opens."""
    ds = open_dataset(root)
    last = int(ds.meta.episodes["dataset_to_index"][episode]) - 1
    image = ds[last][IMAGE_KEY].permute(1, 2, 0).numpy() * 255
    return np.median(image.reshape(-1, 3), axis=0)


def share_of(png: bytes, colour: np.ndarray, tol: int = 10) -> float:
    import cv2

    shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)  # BGR -> RGB
    return float((np.abs(shot - colour).max(-1) <= tol).mean())


def test_served_viewer_loads_the_episode_in_headless_chromium(small_random_dataset):
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: `make install` installs Debian's chromium for this test")
    from playwright.sync_api import sync_playwright

    port = free_port()
    proc = subprocess.Popen([str(GVF), "view", "--root", str(small_random_dataset), "--episode", "0", "--web", "--web-port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url, printed = None, []
        while url is None:  # the address is printed once the whole episode is logged
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "gvf view exited:\n" + "".join(printed)
            printed.append(line)
            found = re.search(r"serving the Rerun web viewer on (\S+)", line)
            url = found.group(1) if found else None
        assert f"localhost:{port}/?url=" in url  # the bare port would open Rerun's welcome screen, no recording

        colour = table_colour(small_random_dataset, 0)
        console, refused, shown = [], [], 0.0
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM),
                                         args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1600, "height": 1000})

            def offline(route):
                if urlparse(route.request.url).hostname in LOCAL:
                    route.continue_()
                else:
                    refused.append(route.request.url)
                    route.abort()

            page.route("**/*", offline)
            page.on("console", lambda m: console.append((m.type, m.text)))
            page.on("pageerror", lambda e: console.append(("pageerror", str(e))))
            page.goto(url)
            deadline = time.time() + 120  # the wasm viewer compiles its shaders on the CPU: tens of seconds
            while time.time() < deadline and shown < 0.01:
                page.wait_for_timeout(5000)
                shown = share_of(page.screenshot(), colour)
            page.wait_for_timeout(5000)  # errors logged while the views settle count too
            browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    messages = [text for _, text in console]
    assert any("Streaming messages from gRPC endpoint" in m for m in messages), "the viewer never connected to the recording"
    # the camera view draws the episode's frame: its table colour covers a visible part of the page (3 % measured)
    assert shown >= 0.01, f"the episode's camera frame is not on screen ({shown:.4f} of the pixels have its table colour)"
    errors = [text for kind, text in console if kind in ("error", "pageerror") and not OFFLINE.search(text)]
    assert not errors, errors
    assert all(urlparse(u).hostname not in LOCAL for u in refused)
