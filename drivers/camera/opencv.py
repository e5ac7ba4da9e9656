"""``OpenCVStereoCamera``: two ``cv2.VideoCapture`` devices as one stereo pair (the real backend).

Each side is a V4L2 device (an index or ``/dev/videoN``), a GStreamer pipeline (a string containing
``!``, e.g. an Aravis/GenICam source ending in ``appsink``), or anything else OpenCV opens (a file, a URL).

Two capture modes:

- ``trigger="software"``: ``wait_pair`` grabs both cameras back to back (``grab`` both, then ``retrieve``
  both, so the two exposures are as close as the devices allow) and labels the pair with the trigger id
  it was called for. For cameras without a trigger input; the laser strobe then must cover the grab.
- ``trigger="hardware"``: the cameras expose on the IO board's trigger lines. Put the cameras in external
  trigger mode with their own tool (``v4l2-ctl -c trigger_mode=1`` on many industrial UVC cameras, the
  GenICam ``TriggerMode=On, TriggerSource=Line0`` in the GStreamer source; OpenCV's ``CAP_PROP_TRIGGER``
  is also tried). A grabber thread per camera stamps every frame on arrival; ``wait_pair`` pairs left and
  right frames first-in first-out, one pair per trigger, so call it once per trigger, in order. A pair
  whose two frames arrive further apart than ``sync_tolerance_s`` is a lost frame on one side: the
  older frame is dropped and a ``CommError`` raised.

Exposure (microseconds) and gain are applied where the device accepts them; ``applied`` says which.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections import deque
from typing import Any

import cv2
import numpy as np

from station.errors import CommError, DeviceError
from station.interfaces import FramePair, Image

log = logging.getLogger(__name__)
DEVICE = "camera"
_V4L2_PATH = re.compile(r"^/dev/video(\d+)$")


def open_capture(source: str | int) -> Any:
    """Open one camera; raises ``DeviceError`` naming the source when OpenCV cannot open it."""
    if isinstance(source, int) or (isinstance(source, str) and source.isdigit()):
        cap = cv2.VideoCapture(int(source), cv2.CAP_V4L2)
    elif m := _V4L2_PATH.match(source):
        cap = cv2.VideoCapture(int(m.group(1)), cv2.CAP_V4L2)
    elif "!" in source:
        cap = cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
    else:
        cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        cap.release()
        raise DeviceError(f"cannot open camera {source!r}", device=DEVICE, detail={"source": str(source)})
    return cap


def _mono(frame: Any) -> Image:
    image = np.asarray(frame)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image)
    return image


class _Grabber:
    """Reads one hardware-triggered camera continuously; frames wait in a queue with arrival times."""

    def __init__(self, cap: Any, name: str) -> None:
        self.cap = cap
        self.frames: deque[tuple[float, Image]] = deque(maxlen=16)
        self.ready = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"grab-{name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ok, frame = self.cap.read()
            t = time.monotonic()
            if not ok:
                time.sleep(0.005)
                continue
            with self.ready:
                self.frames.append((t, _mono(frame)))
                self.ready.notify_all()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


class OpenCVStereoCamera:
    def __init__(
        self,
        left: str | int,
        right: str | int,
        *,
        trigger: str = "software",
        exposure_us: int | None = None,
        gain: float | None = None,
        sync_tolerance_s: float = 0.005,
    ) -> None:
        if trigger not in ("software", "hardware"):
            raise DeviceError(f"trigger must be 'software' or 'hardware', got {trigger!r}", device=DEVICE)
        self.trigger_mode = trigger
        self.exposure_us = exposure_us or 0
        self.sync_tolerance_s = sync_tolerance_s
        self.applied: dict[str, bool] = {}
        self._lock = threading.Lock()
        self._caps = [open_capture(left)]
        try:
            self._caps.append(open_capture(right))
        except DeviceError:
            self._caps[0].release()
            raise
        for side, cap in zip(("left", "right"), self._caps, strict=True):
            self._configure(side, cap, exposure_us, gain)
        self._grabbers: list[_Grabber] = []
        if trigger == "hardware":
            self._grabbers = [_Grabber(c, s) for c, s in zip(self._caps, ("left", "right"), strict=True)]

    def _configure(self, side: str, cap: Any, exposure_us: int | None, gain: float | None) -> None:
        if exposure_us is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
            # V4L2 exposure_time_absolute is in units of 100 us
            self.applied[f"{side}.exposure"] = bool(cap.set(cv2.CAP_PROP_EXPOSURE, exposure_us / 100.0))
        if gain is not None:
            self.applied[f"{side}.gain"] = bool(cap.set(cv2.CAP_PROP_GAIN, gain))
        if self.trigger_mode == "hardware":
            self.applied[f"{side}.trigger"] = bool(cap.set(cv2.CAP_PROP_TRIGGER, 1))

    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair:
        with self._lock:
            if self.trigger_mode == "hardware":
                (t_left, left), (t_right, right) = self._next_hardware_pair(trigger_id, timeout_s)
            else:
                t_left = t_right = time.monotonic()
                if not all(cap.grab() for cap in self._caps):
                    raise CommError(f"camera grab failed for trigger {trigger_id}", device=DEVICE)
                frames = [cap.retrieve() for cap in self._caps]
                if not all(ok for ok, _ in frames):
                    raise CommError(f"camera retrieve failed for trigger {trigger_id}", device=DEVICE)
                left, right = (_mono(f) for _, f in frames)
        # arrival is after readout; the exposure's middle lies half an exposure after its start
        t_exposure = min(t_left, t_right) + 0.5 * self.exposure_us * 1e-6
        return FramePair(
            trigger_id=trigger_id,
            left=left,
            right=right,
            t_exposure_s=t_exposure,
            exposure_us=self.exposure_us,
            meta={"backend": "opencv", "mode": self.trigger_mode, "skew_s": abs(t_left - t_right)},
        )

    def _next_hardware_pair(self, trigger_id: int, timeout_s: float) -> list[tuple[float, Image]]:
        deadline = time.monotonic() + timeout_s
        out = []
        for grabber, side in zip(self._grabbers, ("left", "right"), strict=True):
            with grabber.ready:
                while not grabber.frames:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise CommError(
                            f"no {side} frame for trigger {trigger_id} within {timeout_s:.3f} s",
                            device=DEVICE,
                            detail={"trigger_id": trigger_id, "side": side},
                        )
                    grabber.ready.wait(remaining)
                out.append(grabber.frames.popleft())
        (t_left, _), (t_right, _) = out
        if abs(t_left - t_right) > self.sync_tolerance_s:
            # a frame was lost on one side: the other side's older frame belongs to an earlier trigger
            older = 0 if t_left < t_right else 1
            newer_grabber = self._grabbers[1 - older]
            with newer_grabber.ready:
                newer_grabber.frames.appendleft(out[1 - older])
            raise CommError(
                f"left/right frames {abs(t_left - t_right) * 1e3:.1f} ms apart for trigger {trigger_id}",
                device=DEVICE,
                detail={"trigger_id": trigger_id, "skew_s": abs(t_left - t_right)},
            )
        return out

    def close(self) -> None:
        for grabber in self._grabbers:
            grabber.stop()
        for cap in self._caps:
            cap.release()
