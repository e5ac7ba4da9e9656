"""``ReplayStereoCamera``: serves the frames of a recording folder (DESIGN.md 6), by trigger id.

A replay run fires triggers on a fresh (emulated) board; ``match="trigger_id"`` serves the recorded pair
with the same id, ``match="order"`` serves the recorded captures in file order whatever the id (for a
recording whose board ids do not restart at 1). Either way the original record is in ``meta``.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import cv2

from station.errors import CommError, InputError
from station.interfaces import FramePair

DEVICE = "camera"
EVENTS = "events.jsonl"


def _frame_name(event: dict[str, Any], side: str) -> str | None:
    """The recording writes ``left``/``right``; older drafts nest them in ``frames``."""
    value = event.get(side) or (event.get("frames") or {}).get(side)
    return value if isinstance(value, str) else None


class ReplayStereoCamera:
    def __init__(self, recording_dir: str, match: str = "trigger_id") -> None:
        if match not in ("trigger_id", "order"):
            raise InputError(f"match must be 'trigger_id' or 'order', got {match!r}")
        self.folder = Path(recording_dir)
        self.match = match
        self.events = self._load_events(self.folder / EVENTS)
        self._by_id = {int(e["trigger_id"]): e for e in self.events}
        self._next = 0
        self._lock = threading.Lock()

    @staticmethod
    def _load_events(path: Path) -> list[dict[str, Any]]:
        if not path.is_file():
            raise InputError(
                f"{path}: no such file; a recording folder holds {EVENTS}", detail={"file": str(path)}
            )
        events = []
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                event = json.loads(line)
            except json.JSONDecodeError as exc:
                raise InputError(f"{path}:{n}: expected one JSON object per line ({exc.msg})") from exc
            if not isinstance(event, dict) or not isinstance(event.get("trigger_id"), int):
                raise InputError(f"{path}:{n}: field 'trigger_id': expected an integer")
            for side in ("left", "right"):
                if _frame_name(event, side) is None:
                    raise InputError(f"{path}:{n}: field '{side}': expected a frame file name")
            events.append(event)
        return events

    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair:
        with self._lock:
            if self.match == "order":
                if self._next >= len(self.events):
                    raise CommError(
                        f"recording {self.folder} has no capture left for trigger {trigger_id}",
                        device=DEVICE,
                        detail={"trigger_id": trigger_id, "captures": len(self.events)},
                    )
                event = self.events[self._next]
                self._next += 1
            else:
                found = self._by_id.get(int(trigger_id))
                if found is None:
                    raise CommError(
                        f"recording {self.folder} holds no capture of trigger {trigger_id}",
                        device=DEVICE,
                        detail={"trigger_id": trigger_id},
                    )
                event = found
        left = self._read(event, "left")
        right = self._read(event, "right")
        return FramePair(
            trigger_id=int(trigger_id),
            left=left,
            right=right,
            t_exposure_s=float(event.get("t_exposure_s", 0.0)),
            exposure_us=int(event.get("exposure_us", 0)),
            meta={"recorded": event, "source": str(self.folder)},
        )

    def _read(self, event: dict[str, Any], side: str) -> Any:
        name = _frame_name(event, side)
        assert name is not None
        candidates = [self.folder / name, self.folder / "frames" / name]
        path = next((p for p in candidates if p.is_file()), candidates[0])
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(f"{path}: missing or unreadable frame", detail={"file": str(path)})
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return image

    def close(self) -> None:
        """Nothing to release: frames are read per request."""
