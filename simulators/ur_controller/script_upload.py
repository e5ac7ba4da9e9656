"""What arrives on the script port (30003): detect a complete program and read what the client injected.

The simulator never interprets URScript (docs/ur-rtde-protocol.md 3.3). From an uploaded ``rtde_control``
program it needs only the register offsets (0, or 24 for the upper range) and, for path moves, the
waypoints injected after ``# inject move path``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from simulators.ur_controller.motion import PathWaypoint

_DEF = re.compile(r"^def\s+(\w+)\s*\(\s*\)\s*:", re.MULTILINE)
_INT_OFFSET = re.compile(r"# int register offset\s*\n\s*(\d+)")
_FLOAT_OFFSET = re.compile(r"# float register offset\s*\n\s*(\d+)")
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_MOVE = re.compile(
    rf"\b(movel|movej|movep)\(\s*(p?)\[([^\]]*)\]\s*,\s*a\s*=\s*({_NUM})\s*,\s*v\s*=\s*({_NUM})"
    rf"(?:\s*,\s*r\s*=\s*({_NUM}))?\s*\)"
)
_PATH_MARKER = "# inject move path"


@dataclass
class UploadedProgram:
    name: str
    text: str
    int_register_offset: int = 0
    float_register_offset: int = 0
    path: list[PathWaypoint] = field(default_factory=list)

    @property
    def is_rtde_control(self) -> bool:
        return self.name == "rtde_control"


def parse_program(text: str) -> UploadedProgram | None:
    """The program in ``text`` if it is complete (``def NAME():`` ... a final ``end`` in column 0)."""
    m = _DEF.search(text)
    if m is None:
        return None
    body = text[m.start() :].rstrip()
    if not (body.endswith("\nend") or body == "end"):
        return None
    prog = UploadedProgram(name=m.group(1), text=body)
    mi = _INT_OFFSET.search(body)
    mf = _FLOAT_OFFSET.search(body)
    prog.int_register_offset = int(mi.group(1)) if mi else 0
    prog.float_register_offset = int(mf.group(1)) if mf else prog.int_register_offset
    marker = body.find(_PATH_MARKER)
    if marker >= 0:
        for mv in _MOVE.finditer(body, marker):
            try:
                values = [float(v) for v in mv.group(3).split(",")]
            except ValueError:
                continue
            if len(values) != 6:
                continue
            prog.path.append(
                PathWaypoint(
                    kind=mv.group(1),
                    target=values,
                    accel=float(mv.group(4)),
                    speed=float(mv.group(5)),
                    blend_m=float(mv.group(6) or 0.0),
                )
            )
    return prog


class ProgramAssembler:
    """Accumulates script-port bytes until they form a complete program (uploads may arrive in pieces)."""

    MAX_BYTES = 4_000_000

    def __init__(self) -> None:
        self._text = ""

    def feed(self, data: bytes) -> UploadedProgram | None:
        self._text += data.decode("utf-8", errors="replace")
        if len(self._text) > self.MAX_BYTES:
            self._text = self._text[-self.MAX_BYTES :]
        prog = parse_program(self._text)
        if prog is not None:
            self._text = ""
        return prog

    def pending_lines(self) -> list[str]:
        """Single script lines sent outside any program (logged, not run)."""
        if _DEF.search(self._text):
            return []
        lines, _, rest = self._text.rpartition("\n")
        self._text = rest
        return [ln for ln in lines.split("\n") if ln.strip()]
