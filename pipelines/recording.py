"""Where a Rerun recording goes (a .rrd file or a locally served web viewer), and the images gvf logs to it.

`gvf view` and `gvf plan` both record through here, so they name their outputs and ports the same way.
"""

from __future__ import annotations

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

    def __post_init__(self):
        if self.save is None and not self.web:
            raise ValueError("give --save FILE.rrd to write a recording, or --web to serve the viewer")
        for name in ("web_port", "grpc_port"):
            if not 1 <= getattr(self, name) <= 65535:
                raise ValueError(f"--{name.replace('_', '-')} {getattr(self, name)} is not a port; give 1..65535")
        if self.web and self.web_port == self.grpc_port:
            raise ValueError(f"--web-port and --grpc-port are both {self.web_port}; give two different ports")


def start_recording(name: str, blueprint, sink: Sink) -> str | None:
    """A Rerun recording that goes to the sink; returns the viewer's address when serving. The address names the
    recording's gRPC server in `?url=`: the bare port opens Rerun's welcome screen with no recording in it."""
    import rerun as rr

    if sink.save is not None:
        rr.init(name, spawn=False, default_blueprint=blueprint)
        Path(sink.save).parent.mkdir(parents=True, exist_ok=True)
        rr.save(sink.save, default_blueprint=blueprint)
        return None
    rr.init(name, spawn=False)
    uri = rr.serve_grpc(grpc_port=sink.grpc_port)
    # A served recording ignores rr.init's blueprint, so it is sent down the stream. Not as serve_grpc's
    # default_blueprint: with it, serve_grpc never returned in 2 of 12 tries (rerun-sdk 0.33.1), 0 of 16 this way.
    rr.send_blueprint(blueprint)
    rr.serve_web_viewer(open_browser=False, web_port=sink.web_port, connect_to=uri)
    return f"http://localhost:{sink.web_port}/?url={quote(uri, safe='')}"


def serve_until_interrupted(viewer_url: str | None) -> None:
    """Keep the web viewer (and the recording's server) up until Ctrl-C; nothing to do for a saved file."""
    if viewer_url is None:
        return
    print(f"serving the Rerun web viewer on {viewer_url} (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass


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
