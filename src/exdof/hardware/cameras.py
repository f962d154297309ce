"""Cameras for a real arm: a THETA (or any 360 camera, device or video file) as dual-fisheye views.

A :class:`Camera` has ``camera`` (the :class:`~exdof.geometry.DualFisheye` model its views are
in) and ``read() -> (H, 2H, 3)`` uint8 (front lens left). Three kinds, one code path from
:func:`open_camera`:

- ``dualfisheye``: raw side-by-side lens images (THETA S over USB/HDMI, 1280x720, or its video
  files) cropped by a :class:`~exdof.geometry.theta.ThetaLayout` (measured by :func:`calibrate`,
  or THETA S's default scaled to the frame size);
- ``equirect``: stitched equirectangular frames (THETA V, Z1, X over UVC, 1920x960 or 3840x1920;
  any 2:1 panorama) converted by :func:`~exdof.geometry.equirect.equirect_to_dualfisheye`;
- ``sim``: a simulated world rendered at the arm's joints (the fake arm's camera).

Sources: a V4L2 device (``/dev/video0``), a device index (``0``) or a video file (OpenCV, the
``[robot]`` extra); PyPI's OpenCV has no GStreamer, so a THETA V/Z1 is read through a
v4l2loopback device (docs/real-robot.md).

Camera files (JSON, :func:`save_camera_file`): the kind, the layout and the lens model of the
views. A controller refuses a camera whose lens model differs from its runs'
(:func:`check_camera`).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from exdof.control.controllers import camera_key
from exdof.errors import CameraError, ConfigError, ControllerError, ShapeError
from exdof.geometry import DualFisheye
from exdof.geometry.equirect import equirect_to_dualfisheye
from exdof.geometry.theta import THETA_S_1280x720, ThetaLayout, crop_dual_fisheye

__all__ = [
    "CAMERA_KINDS",
    "THETA_FOV_DEG",
    "Camera",
    "VideoSource",
    "calibrate",
    "check_camera",
    "find_image_circles",
    "load_camera_file",
    "open_camera",
    "save_camera_file",
]

#: ``--camera KIND:SOURCE`` kinds and the frames each delivers.
CAMERA_KINDS = {
    "theta-s": "dualfisheye",
    "dualfisheye": "dualfisheye",
    "theta-v": "equirect",
    "theta-z1": "equirect",
    "theta-x": "equirect",
    "equirect": "equirect",
    "sim": "sim",
}
#: The field of view of one THETA lens (deg), the Theta SC's measured 202 (../shared/REFERENCE.md).
THETA_FOV_DEG = 202.0


class VideoSource:
    """Raw RGB frames ``(Hf, Wf, 3)`` uint8 from a V4L2 device, a device index or a video file.

    A device (``live``, the default for ``/dev/...`` and indices) is read continuously by a
    background thread that keeps only the newest frame, and ``read()`` returns the second frame
    that arrives after it is called: its exposure started after the call, so a view taken after
    a motion never shows the arm before it (a device queues a few old frames otherwise). A file
    is read frame by frame.
    """

    def __init__(self, source: str | int, live: bool | None = None, timeout: float = 2.0) -> None:
        try:
            import cv2
        except ImportError as exc:
            raise CameraError("cameras need OpenCV: pip install 'exdof[robot]'") from exc
        self._cv2 = cv2
        self.source, self.timeout = source, timeout
        src = int(source) if isinstance(source, str) and source.isdigit() else source
        if isinstance(src, str) and not src.startswith("/dev/") and not Path(src).exists():
            raise CameraError(f"no video file or device {src!r}")
        self.live = (isinstance(src, int) or str(src).startswith("/dev/")) if live is None else live
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            raise CameraError(f"cannot open the camera or video {source!r} (is it in use, or not a video?)")
        if self.live:
            self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            self._cond = threading.Condition()
            self._frame, self._seq, self._done = None, 0, False
            self._thread = threading.Thread(target=self._run, name=f"camera {source}", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            ok, frame = self._cap.read()
            with self._cond:
                if self._done or not ok or frame is None:
                    self._done = True
                    self._cond.notify_all()
                    return
                self._frame, self._seq = frame, self._seq + 1
                self._cond.notify_all()

    def read(self) -> np.ndarray:
        if not self.live:
            ok, frame = self._cap.read()
            if not ok or frame is None:
                raise CameraError(f"no frame from {self.source!r} (the video ended)")
            return self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB)
        with self._cond:
            want = self._seq + 2
            if not self._cond.wait_for(lambda: self._seq >= want or self._done, timeout=self.timeout):
                raise CameraError(f"no new frame from {self.source!r} in {self.timeout} s (is the camera on?)")
            if self._seq < want:
                raise CameraError(f"no frame from {self.source!r} (the device stopped, or the video ended)")
            frame = self._frame
        return self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        if self.live:
            with self._cond:
                self._done = True
            self._thread.join(timeout=self.timeout)
        self._cap.release()


class Camera:
    """Dual-fisheye views ``(H, 2H, 3)`` uint8 in ``camera``'s model from a raw frame source.

    Args:
        kind: ``dualfisheye``, ``equirect`` or ``sim``.
        read_raw: ``() -> (Hf, Wf, 3)`` uint8 raw frames (a :class:`VideoSource`'s ``read``), or
            for ``sim`` the rendered views themselves.
        camera: the views' model (its ``size`` is the pixels per lens).
        layout: where the image circles are in a ``dualfisheye`` frame (default: THETA S's,
            scaled to the frame size on the first frame).
    """

    def __init__(
        self,
        kind: str,
        read_raw: Callable[[], np.ndarray],
        camera: DualFisheye,
        layout: ThetaLayout | None = None,
        close: Callable[[], None] | None = None,
    ) -> None:
        if kind not in ("dualfisheye", "equirect", "sim"):
            raise ConfigError(f"camera kind must be dualfisheye, equirect or sim, got {kind!r}")
        self.kind, self._read, self.camera, self.layout = kind, read_raw, camera, layout
        self._close = close

    def read(self) -> np.ndarray:
        raw = np.asarray(self._read())
        if raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype != np.uint8:
            raise CameraError(f"frames must be (H, W, 3) uint8 RGB, got {raw.shape} {raw.dtype}")
        H = self.camera.size
        if self.kind == "sim":
            if raw.shape[:2] != (H, 2 * H):
                raise CameraError(f"rendered views must be ({H}, {2 * H}, 3), got {raw.shape}")
            return raw
        x = torch.from_numpy(np.ascontiguousarray(raw)).permute(2, 0, 1)
        if self.kind == "equirect":
            if raw.shape[1] != 2 * raw.shape[0]:
                raise CameraError(
                    f"equirectangular frames are twice as wide as high, got {raw.shape[1]}x{raw.shape[0]}"
                )
            out = equirect_to_dualfisheye(x[None], self.camera)[0]
        else:
            if self.layout is None or tuple(self.layout.frame_size) != (raw.shape[1], raw.shape[0]):
                base = self.layout or THETA_S_1280x720
                try:
                    self.layout = base.scaled(raw.shape[1], raw.shape[0])
                except ShapeError as exc:
                    raise CameraError(f"{exc} (calibrate this camera: exdof calibrate-camera)") from exc
            out = crop_dual_fisheye(x, H, self.layout)
        return out.permute(1, 2, 0).contiguous().numpy()

    def close(self) -> None:
        if self._close is not None:
            self._close()


def open_camera(spec: str, size: int = 64, camera_file: str | Path | None = None, render=None) -> Camera:
    """A :class:`Camera` from ``KIND:SOURCE`` (``theta-s:/dev/video0``, ``theta-z1:/dev/video2``,
    ``equirect:pano.mp4``, ``dualfisheye:0``) or ``sim`` (``render``: ``() -> (H, 2H, 3)`` views).

    ``camera_file`` (from :func:`calibrate`) gives the layout and the views' lens model; its kind
    must agree with the spec's. Without one the views are equidistant 180 deg at ``size`` px per
    lens (the shipped runs' model) and a ``dualfisheye`` frame is cropped with THETA S's layout.
    """
    kind, _, source = spec.partition(":")
    if kind not in CAMERA_KINDS:
        raise ConfigError(f"unknown camera {spec!r}: KIND:SOURCE with KIND one of {sorted(CAMERA_KINDS)}")
    frames = CAMERA_KINDS[kind]
    layout, cam = None, DualFisheye(size)
    if camera_file is not None:
        doc = load_camera_file(camera_file)
        if doc["kind"] != frames:
            raise CameraError(f"{camera_file} is a {doc['kind']} camera file, but {spec!r} gives {frames} frames")
        cam = DualFisheye.from_dict({**doc["lens"], "size": size})
        layout = doc.get("layout")
    if frames == "sim":
        if render is None:
            raise ConfigError("a sim camera renders a simulated world: it needs --robot sim or --host fake")
        return Camera("sim", render, cam)
    if not source:
        raise ConfigError(f"camera {spec!r} names no source: {kind}:/dev/videoN, {kind}:N or {kind}:FILE")
    video = VideoSource(source)
    return Camera(frames, video.read, cam, layout=layout, close=video.close)


# ---------------------------------------------------------------------- calibration
def find_image_circles(frame: np.ndarray, threshold: float | None = None) -> list[tuple[float, float, float]]:
    """The two image circles ``[(cx, cy, r) left, (cx, cy, r) right]`` (raw pixel-index
    coordinates, px) of a side-by-side dual-fisheye frame ``(Hf, Wf, 3)`` uint8.

    Each half's circle is fitted (least squares, Kasa's method, then refitted without the worst
    tenth of the points) to the outermost pixels brighter than ``threshold`` (default: a third of
    the way from the darkest to the median brightness) in every row and column: the rim, where the
    lens image meets the black border.

    Raises:
        CameraError: a half has no clear circle (a dark scene: point the camera at a lit room).
    """
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3:
        raise ShapeError(f"frame must be (H, W, 3), got {f.shape}")
    lum = f.astype(np.float64).mean(axis=2)
    t = threshold if threshold is not None else lum.min() + (np.median(lum) - lum.min()) / 3
    W = lum.shape[1]
    out = []
    for x0, x1 in ((0, W // 2), (W // 2, W)):
        bright = lum[:, x0:x1] > t
        pts = []
        for axis in (0, 1):  # rows, then columns: first and last bright pixel of each
            b = bright if axis == 0 else bright.T
            has = b.any(axis=1)
            idx = np.flatnonzero(has)
            first, last = b[has].argmax(axis=1), b.shape[1] - 1 - b[has][:, ::-1].argmax(axis=1)
            for ends in (first, last):
                pts += [(e + x0, i) if axis == 0 else (i + x0, e) for i, e in zip(idx, ends, strict=True)]
        if len(pts) < 20:
            raise CameraError(f"no image circle found in the frame's {'left' if x0 == 0 else 'right'} half")
        out.append(_fit_circle(np.asarray(pts, dtype=np.float64)))
    return out


def _fit_circle(p: np.ndarray) -> tuple[float, float, float]:
    """Kasa's least-squares circle through points ``(n, 2)``, refitted on the best 90%."""
    for _ in range(2):
        A = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
        b = (p**2).sum(axis=1)
        (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
        r = math.sqrt(max(c + cx * cx + cy * cy, 0.0))
        res = np.abs(np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r)
        p = p[res <= np.quantile(res, 0.9)]
    if not (r > 5 and math.isfinite(r)):
        raise CameraError("the image circle fit failed (no clear rim)")
    return float(cx), float(cy), float(r)


def calibrate(frame: np.ndarray, size: int = 64, lens_fov_deg: float = THETA_FOV_DEG) -> dict:
    """A dual-fisheye camera file from one raw frame: the image circles found
    (:func:`find_image_circles`), cropped to 180 deg of equidistant view (the rim is
    ``lens_fov_deg``), the views equidistant 180 deg at ``size`` px per lens."""
    (lx, ly, lr), (rx, ry, rr) = find_image_circles(frame)
    if not 180.0 <= lens_fov_deg <= 360.0:
        raise ConfigError(f"lens_fov_deg must be 180-360 (a fisheye's field of view), got {lens_fov_deg}")
    radius = 0.5 * (lr + rr) * 180.0 / lens_fov_deg
    layout = ThetaLayout(frame_size=(frame.shape[1], frame.shape[0]), centers=((lx, ly), (rx, ry)), radius=radius)
    return {
        "kind": "dualfisheye",
        "layout": layout,
        "lens": DualFisheye(size).to_dict(),
        "circles": [[lx, ly, lr], [rx, ry, rr]],
        "lens_fov_deg": lens_fov_deg,
    }


def save_camera_file(doc: dict, path: str | Path) -> Path:
    """Write a camera file (:func:`calibrate`'s dict) as JSON."""
    path = Path(path)
    out = dict(doc)
    if isinstance(out.get("layout"), ThetaLayout):
        out["layout"] = asdict(out["layout"])
    path.write_text(json.dumps(out, indent=1))
    return path


def load_camera_file(path: str | Path) -> dict:
    """A camera file: ``kind``, ``lens`` (a :meth:`DualFisheye.to_dict`), and for
    ``dualfisheye`` its ``layout`` as a :class:`ThetaLayout`."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        kind, lens = doc["kind"], doc["lens"]
    except FileNotFoundError:
        raise CameraError(f"no camera file {path}: make one with exdof calibrate-camera") from None
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CameraError(f"{path} is not a camera file (needs kind and lens): {exc}") from exc
    if kind not in ("dualfisheye", "equirect"):
        raise CameraError(f"{path}: kind must be dualfisheye or equirect, got {kind!r}")
    if kind == "dualfisheye":
        lay = doc.get("layout")
        if not isinstance(lay, dict):
            raise CameraError(f"{path}: a dualfisheye camera file needs its layout")
        doc["layout"] = ThetaLayout(
            frame_size=tuple(lay["frame_size"]),
            centers=tuple(tuple(c) for c in lay["centers"]),
            radius=float(lay["radius"]),
            rotation_deg=tuple(lay.get("rotation_deg", (0.0, 0.0))),
            mirror=tuple(lay.get("mirror", (False, False))),
        )
    DualFisheye.from_dict({**lens, "size": int(lens.get("size", 64))})  # a valid lens, or LensModelError
    return doc


def check_camera(camera: DualFisheye, trained: DualFisheye) -> None:
    """Refuse a camera whose lens model (all but the pixel count) differs from the runs'.

    Raises:
        ControllerError: the models differ (the message gives both).
    """
    a, b = camera_key(camera), camera_key(trained)
    if a != b:
        raise ControllerError(
            f"the camera's lens model {a} is not the one the runs were trained with {b}: "
            "use runs trained for this camera, or a camera file with their model"
        )
