"""Where a Rerun recording goes (a .rrd file or a locally served web viewer), and the images gvf logs to it.

`gvf view` and `gvf plan` both record through here, so they name their outputs and ports the same way.
"""

from __future__ import annotations

import ipaddress
import os
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np


@dataclass(frozen=True)
class Sink:
    """Where a recording goes: `save` (.rrd), or a web viewer served on this machine."""

    save: Path | None = None
    """Write the recording to this .rrd file (None: do not write one)."""
    web: bool = False
    """Serve Rerun's web viewer and stream the recording to it (the command then runs until Ctrl-C)."""
    web_port: int = 9090
    """Port of the web viewer's page."""
    grpc_port: int = 9876
    """Port of the gRPC server the page reads the recording from (Rerun's default)."""
    host: str = "127.0.0.1"
    """Address both servers listen on: this machine only by default; 0.0.0.0 (or a interface's address) exposes the
    recording to the network."""

    def __post_init__(self):
        if self.save is None and not self.web:
            raise ValueError("give --save FILE.rrd to write a recording, or --web to serve the viewer")
        for name in ("web_port", "grpc_port"):
            if not 1 <= getattr(self, name) <= 65535:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(self, name)} is not a port; give 1..65535")
        if self.web and self.web_port == self.grpc_port:
            raise ValueError(f"--web-port and --grpc-port are both {self.web_port}; give two different ports")
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            raise ValueError(f"--host {self.host!r} is not an IP address; give 127.0.0.1 (this machine only, the default), "
                             "0.0.0.0 (every interface) or one interface's address") from None
        if self.host != Sink.host and not self.web:
            raise ValueError("--host is where --web serves the viewer; it does nothing for --save")

    @property
    def reach(self) -> str:
        """The address this machine reaches the servers at: the host, or loopback when they listen on every interface."""
        return "127.0.0.1" if ipaddress.ip_address(self.host).is_unspecified else self.host


def start_recording(name: str, blueprint, sink: Sink) -> str | None:
    """A Rerun recording that goes to the sink; returns the viewer's address when serving. The address names the
    recording's gRPC server in `?url=`: the bare port opens Rerun's welcome screen with no recording in it."""
    import rerun as rr

    if sink.save is not None:
        rr.init(name, spawn=False, default_blueprint=blueprint)
        Path(sink.save).parent.mkdir(parents=True, exist_ok=True)
        rr.save(sink.save, default_blueprint=blueprint)
        return None
    # rerun-sdk's own serve calls listen on every interface and take no address; the rerun binary's --bind does
    server = _serve(sink)
    uri = f"rerun+http://{sink.reach}:{sink.grpc_port}/proxy"
    rr.init(name, spawn=False)
    rr.connect_grpc(uri)
    rr.send_blueprint(blueprint)  # a served recording ignores rr.init's blueprint: it goes down the stream
    _SERVERS.append(server)
    return f"http://{sink.reach}:{sink.web_port}/?url={quote(uri, safe='')}"


_SERVERS: list[subprocess.Popen] = []  # the viewer servers this process started (stopped by serve_until_interrupted)


def _serve(sink: Sink, timeout: float = 60.0) -> subprocess.Popen:
    """Start `rerun --serve-web` on sink.host (the web page and the gRPC proxy the SDK logs to and the page reads from)
    and wait until both ports answer. It dies with this process (PR_SET_PDEATHSIG); one that cannot start (a port in
    use) is reported with what it said."""
    log = tempfile.TemporaryFile("w+")
    args = [rerun_binary(), "--serve-web", "--bind", sink.host, "--port", str(sink.grpc_port),
            "--web-viewer-port", str(sink.web_port), "--hide-welcome-screen"]
    from gvf.pipelines.collect import die_with_parent

    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, preexec_fn=lambda: die_with_parent(signal.SIGTERM))
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            log.seek(0)
            raise ValueError(f"the Rerun viewer server on {sink.host} (ports {sink.web_port}, {sink.grpc_port}) did not "
                               f"start: {log.read()[-800:].strip()}")
        if all(_answers(sink.reach, port) for port in (sink.grpc_port, sink.web_port)):
            return proc
        time.sleep(0.1)
    proc.kill()
    raise ValueError(f"the Rerun viewer server on {sink.host} did not listen within {timeout:.0f} s")


def rerun_binary() -> str:
    """The rerun executable that rerun-sdk ships (as `python -m rerun_cli` finds it), run directly: the Python wrapper
    would not pass a terminate on to it, and the servers would outlive the command."""
    import rerun_cli

    return os.environ.get("RERUN_CLI_PATH") or str(Path(rerun_cli.__file__).parent / "rerun")


def _answers(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def serve_until_interrupted(viewer_url: str | None) -> None:
    """Keep the web viewer (and the recording's server) up until Ctrl-C; nothing to do for a saved file."""
    if viewer_url is None:
        return
    import rerun as rr

    rr.get_global_data_recording().flush(timeout_sec=60)  # the whole recording is on the server before the address is shown
    # Ctrl-C stops the viewer even where the parent left SIGINT ignored (a shell's background job, a test runner's
    # worker): an ignored SIGINT is inherited, and Python then installs no handler of its own
    signal.signal(signal.SIGINT, signal.default_int_handler)
    print(f"serving the Rerun web viewer on {viewer_url} (Ctrl-C to stop)", flush=True)
    try:
        while all(server.poll() is None for server in _SERVERS):
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        # the SDK lets go of the server first: at exit it would flush to a server gone, retrying for minutes
        rr.disconnect()
        for server in _SERVERS:
            server.terminate()
            server.wait(timeout=10)


def heatmap(prob: np.ndarray) -> np.ndarray:
    """(H, W) probability map -> (H, W, 3) uint8 image, scaled to its maximum (visible however spread it is)."""
    import cv2

    scaled = (255 * prob / max(float(prob.max()), 1e-12)).astype(np.uint8)
    return cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)[..., ::-1].copy()


def flow_image(motion: np.ndarray, scale: float = 8.0) -> np.ndarray:
    """(2, H, W) displacement in pixels -> (H, W, 3) uint8: hue is the direction, brightness the length (full at `scale` px)."""
    import cv2

    dx, dy = motion
    mag, ang = cv2.cartToPolar(dx.astype(np.float32), dy.astype(np.float32), angleInDegrees=True)
    hsv = np.zeros((*dx.shape, 3), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(255 * mag / scale, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
