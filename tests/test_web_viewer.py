"""`gvf view --web` opened in a real browser: headless Chromium (Debian's, with its software rasteriser) driven by
Playwright loads the served viewer, connects to the recording, draws the episode's camera frames in the blueprint's
layout, and logs no errors to the console. The machine is offline, so requests to other hosts (Rerun's telemetry,
web fonts, the examples manifest) are refused at once and the errors they cause are told apart from the viewer's own.

The viewer and the browser each run with a deadline, and are killed with everything they started when it passes or
the test is interrupted: a wedged Chromium or Playwright driver fails this test, it never stalls the suite. Chromium
starts in a session of its own and its crash handler leaves it (re-parented), out of reach of a process-group kill, so
the browser side makes itself the subreaper of what it starts (orphans stay below it) and the kill walks /proc's
parent links. Output goes to files, not pipes, so a process that outlives the kill cannot block the read. The browser
runs at a lower priority, so it takes the cores the suite's other tests leave idle rather than starving them.
Run as a script (`python test_web_viewer.py URL R,G,B`), this file is the browser side: it prints what it saw as JSON.
"""

from __future__ import annotations

import ctypes
import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

CHROMIUM = Path("/usr/bin/chromium")
LOCAL = {"localhost", "127.0.0.1"}
# What a refused request to another host prints (and nothing else may be an error)
OFFLINE = re.compile(r"Failed to load resource: net::ERR_FAILED|TypeError: Failed to fetch|Failed to load examples")
BROWSER_SECONDS = 480  # the browser side's deadline: it takes ~40 s here, ~110 s with both cores busy
DRAW_SECONDS = 300  # the wasm viewer compiles its shaders on the CPU: tens of seconds, minutes on a busy machine
SHOT_MS = 90_000  # one screenshot of the software-rasterised page: seconds, over 30 s on a loaded machine
PR_SET_CHILD_SUBREAPER = 36  # prctl(2)


def stat_fields(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the name (state, parent pid, ...); None once the process is gone.
    The name, in parentheses, may hold spaces and parentheses itself: the fields start after the last ')'."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2:].split()


def parents() -> dict[int, int]:
    """pid -> parent pid of every process, from /proc."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (fields := stat_fields(int(entry.name))) is not None:  # not /proc/self; not ended
            found[int(entry.name)] = int(fields[1])
    return found


def kill_tree(pid: int) -> None:
    """SIGKILL `pid` and every process below it. Each round stops the whole tree first, so nothing forks or is
    re-parented between the walk and the kill; a second round catches what a race let through."""
    assert pid != os.getpid(), "kill_tree kills what is below this process, never itself"
    for _ in range(2):
        links, tree, todo = parents(), set(), [pid]
        while todo:
            p = todo.pop()
            if p not in tree and (p == pid or p in links):
                tree.add(p)
                todo.extend(child for child, parent in links.items() if parent == p)
        for sig in (signal.SIGSTOP, signal.SIGKILL):
            for p in tree:
                try:
                    os.kill(p, sig)
                except ProcessLookupError:
                    pass


def kill_descendants() -> None:
    """Kill everything below this process (not itself): what Chromium leaves behind when it closes."""
    links = parents()
    for child in [c for c, parent in links.items() if parent == os.getpid()]:
        kill_tree(child)


def share_of(png: bytes, colour: np.ndarray, tol: int = 10) -> float:
    import cv2

    shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)  # BGR -> RGB
    return float((np.abs(shot - colour).max(-1) <= tol).mean())


def browse(url: str, colour: np.ndarray) -> dict:
    """Open `url` in headless Chromium; wait (up to 300 s) until `colour` covers 1 % of the page; collect the console."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    console, refused, shown = [], [], 0.0
    with sync_playwright() as pw:
        # --disable-dev-shm-usage: a container's /dev/shm is often 64 MB, too small for the wasm viewer's tab
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), timeout=60_000,
                                     args=["--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                                           "--enable-unsafe-swiftshader", "--disable-crash-reporter"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.set_default_timeout(60_000)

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
            deadline = time.time() + DRAW_SECONDS
            while time.time() < deadline and shown < 0.01:
                page.wait_for_timeout(5000)
                try:
                    shown = share_of(page.screenshot(timeout=SHOT_MS), colour)
                except PlaywrightTimeout:  # a page too busy to be captured has not drawn yet
                    pass
            page.wait_for_timeout(5000)  # errors logged while the views settle count too
        finally:
            browser.close()
    return {"console": console, "refused": refused, "shown": shown}


if __name__ == "__main__":
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)  # orphans of Chromium stay below us
    # Ordinary scheduling, whatever the suite's worker runs under: once a worker was found at SCHED_FIFO 99 (set by
    # nothing of gvf's), and the browser and Playwright driver, real-time too, spun on both cores for 20 min, starving
    # every deadline meant to stop them (a real-time process is not preempted by one of the same priority)
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.nice(10)  # the suite's other tests come first
    try:
        print(json.dumps(browse(sys.argv[1], np.array([float(c) for c in sys.argv[2].split(",")]))))
    finally:
        kill_descendants()
    sys.exit(0)

import pytest  # noqa: E402 (the browser side above needs none of the test's imports)

from conftest import GVF  # noqa: E402
from gvf_data.constants import IMAGE_KEY  # noqa: E402
from gvf_data.dataset import open_dataset  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> str | None:
    """The IPv4 address a socket LISTENs on at `port` (from /proc/net/tcp, as `ss -ltn` shows it); None if none does."""
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, _, st = line.split()[1:4]
        address, hex_port = local.split(":")
        if st == "0A" and int(hex_port, 16) == port:  # 0A: TCP_LISTEN
            return ".".join(str(b) for b in reversed(bytes.fromhex(address)))
    return None


def served(args: list[str], timeout: float = 240) -> tuple[subprocess.Popen, str]:
    """Start a `gvf` command that serves the viewer; (the process, the address it printed)."""
    proc = subprocess.Popen([str(GVF), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        return proc, printed_url(proc, timeout)
    except BaseException:
        kill_tree(proc.pid)
        raise


def test_the_served_viewer_listens_where_host_says_and_stops_with_the_command(small_random_dataset):
    """--host 0.0.0.0 exposes both servers on every interface; Ctrl-C stops them; a bad --host, --host without --web
    and a port already taken are refused naming what to give."""
    port, grpc_port = free_port(), free_port()
    proc, url = served(["view", "--root", str(small_random_dataset), "--episode", "0", "--web", "--host", "0.0.0.0",
                        "--web-port", str(port), "--grpc-port", str(grpc_port)])
    try:
        assert listening(port) == listening(grpc_port) == "0.0.0.0"
        with socket.socket() as taken:  # the viewer's port held by someone else: refused, not a hang
            taken.bind(("127.0.0.1", 0))
            taken.listen()
            clash = subprocess.run([str(GVF), "view", "--root", str(small_random_dataset), "--web", "--web-port",
                                    str(taken.getsockname()[1]), "--grpc-port", str(free_port())],
                                   capture_output=True, text=True, timeout=240)
        assert clash.returncode == 2 and "did not start" in clash.stderr, clash.stderr[-2000:]
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
        proc.wait(timeout=60)
        assert proc.returncode == 0 and listening(port) is None and listening(grpc_port) is None, "the servers stop with it"
    finally:
        kill_tree(proc.pid)
    for args, said in ((["--web", "--host", "localhost"], "--host 'localhost' is not an IP address; give 127.0.0.1"),
                       (["--save", "x.rrd", "--host", "0.0.0.0"], "--host is where --web serves the viewer")):
        bad = subprocess.run([str(GVF), "view", "--root", str(small_random_dataset), *args], capture_output=True, text=True)
        assert bad.returncode == 2 and said in bad.stderr, bad.stderr


def table_colour(root: Path, episode: int) -> np.ndarray:
    """The episode's last camera frame's median colour (the table's): the viewer shows that frame when it opens."""
    ds = open_dataset(root)
    last = int(ds.meta.episodes["dataset_to_index"][episode]) - 1
    image = ds[last][IMAGE_KEY].permute(1, 2, 0).numpy() * 255
    return np.median(image.reshape(-1, 3), axis=0)


def printed_url(proc: subprocess.Popen, timeout: float) -> str:
    """The address `gvf view --web` prints once the whole episode is logged; fails (never blocks) if it does not come."""
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    printed, deadline = [], time.time() + timeout
    while time.time() < deadline:
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            assert proc.poll() is None, "gvf view exited:\n" + "".join(printed)
            continue
        printed.append(line)
        if found := re.search(r"serving the Rerun web viewer on (\S+)", line):
            return found.group(1)
    pytest.fail(f"gvf view printed no address in {timeout:.0f} s:\n" + "".join(printed))


def run_bounded(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    """Run `args`; past `timeout`, or if the test is interrupted, kill it with whatever it started (and fail)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(args, stdout=out, stderr=err, text=True, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill_tree(proc.pid)
            proc.wait(timeout=30)
            err.seek(0)
            pytest.fail(f"{' '.join(args[:2])} did not finish in {timeout:.0f} s; killed:\n{err.read()[-3000:]}")
        except BaseException:  # pytest-timeout or ^C: nothing of it may outlive the test
            kill_tree(proc.pid)
            raise
        out.seek(0), err.seek(0)
        return subprocess.CompletedProcess(args, proc.returncode, out.read(), err.read())


@pytest.mark.timeout(BROWSER_SECONDS + 240)  # every wait below is bounded; this is the backstop
def test_served_viewer_loads_the_episode_in_headless_chromium(small_random_dataset):
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: `make install` installs Debian's chromium for this test")
    port, grpc_port = free_port(), free_port()  # not Rerun's fixed default: another server may hold it
    proc, url = served(["view", "--root", str(small_random_dataset), "--episode", "0", "--web",
                        "--web-port", str(port), "--grpc-port", str(grpc_port)])
    try:
        assert f"127.0.0.1:{port}/?url=" in url and str(grpc_port) in url  # the bare port would open Rerun's welcome screen
        assert listening(port) == listening(grpc_port) == "127.0.0.1", "both servers stay on this machine by default"
        colour = table_colour(small_random_dataset, 0)
        browser = run_bounded([sys.executable, __file__, url, ",".join(map(str, colour))], BROWSER_SECONDS)
    finally:
        kill_tree(proc.pid)  # the viewer's servers with it; nothing of it is checked after this
        proc.wait(timeout=30)
    assert browser.returncode == 0, browser.stderr[-3000:]
    seen = json.loads(browser.stdout.strip().splitlines()[-1])

    messages = [text for _, text in seen["console"]]
    assert any("Streaming messages from gRPC endpoint" in m for m in messages), "the viewer never connected to the recording"
    # the camera view draws the episode's frame: its table colour covers a visible part of the page (3 % measured)
    assert seen["shown"] >= 0.01, f"the episode's camera frame is not on screen ({seen['shown']:.4f} of the pixels have its table colour)"
    errors = [text for kind, text in seen["console"] if kind in ("error", "pageerror") and not OFFLINE.search(text)]
    assert not errors, errors
    assert all(urlparse(u).hostname not in LOCAL for u in seen["refused"])


ORPHANING = f"""
import ctypes, os, time
ctypes.CDLL(None).prctl({PR_SET_CHILD_SUBREAPER}, 1, 0, 0, 0)  # a subreaper, as the browser side
if os.fork() == 0:  # a child that starts a session of its own (as Playwright starts Chromium) ...
    os.setsid()
    orphan = os.fork()
    if orphan == 0:  # ... and a grandchild that it leaves behind (as Chromium's crash handler)
        time.sleep(600)
    else:
        print(orphan, flush=True)
        os._exit(0)
time.sleep(600)
"""


def state(pid: int) -> str | None:
    """A process's state letter from /proc (R, S, T, Z, ...); None once it is gone."""
    fields = stat_fields(pid)
    return fields[0] if fields else None


def test_kill_tree_reaches_an_orphan_in_a_session_of_its_own():
    proc = subprocess.Popen([sys.executable, "-c", ORPHANING], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        orphan = int(proc.stdout.readline())
        deadline = time.time() + 30
        while parents().get(orphan) != proc.pid and time.time() < deadline:  # its parent has exited
            time.sleep(0.1)
        assert parents()[orphan] == proc.pid  # re-parented to the subreaper, not to init
        assert os.getsid(orphan) != os.getpgid(proc.pid)  # a process-group kill would miss it
        kill_tree(proc.pid)
        proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        deadline = time.time() + 30
        while state(orphan) not in ("Z", None) and time.time() < deadline:
            time.sleep(0.1)
        assert state(orphan) in ("Z", None)  # killed: gone, or a zombie until init reaps it
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
