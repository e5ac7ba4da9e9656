"""Script-port parsing: complete programs, injected register offsets and injected path moves."""

from __future__ import annotations

from simulators.ur_controller.script_upload import ProgramAssembler, parse_program

PROGRAM = """def rtde_control():
  global reg_offset_float = 0
  # float register offset
24
  # int register offset
24
  def exec_move_path():
    # inject move path
    signal_async_progress(0)
\tmovel(p[0.1,-0.2,0.3,0.0,3.14,0.0],a=1.2,v=0.25,r=0.0)
    signal_async_progress(1)
\tmovej([0.0,-1.57,1.57,-1.57,-1.57,0.0],a=1.4,v=1.05,r=0.01)
  end
  movel(target, a=acc, v=vel)
end
"""


def test_a_complete_program_with_upper_range_offsets_and_a_path() -> None:
    prog = parse_program(PROGRAM)
    assert prog is not None and prog.name == "rtde_control" and prog.is_rtde_control
    assert prog.int_register_offset == 24 and prog.float_register_offset == 24
    assert [w.kind for w in prog.path] == ["movel", "movej"]
    assert prog.path[0].target == [0.1, -0.2, 0.3, 0.0, 3.14, 0.0]
    assert (prog.path[0].accel, prog.path[0].speed, prog.path[1].blend_m) == (1.2, 0.25, 0.01)


def test_program_in_pieces_is_recognised_only_when_complete() -> None:
    asm = ProgramAssembler()
    data = PROGRAM.encode()
    cut = len(data) // 2
    assert asm.feed(data[:cut]) is None
    prog = asm.feed(data[cut:])
    assert prog is not None and len(prog.path) == 2
    # the next upload starts fresh
    assert asm.feed(b"def other():\n  textmsg(1)\n") is None
    assert asm.feed(b"end\n") is not None


def test_lower_range_default_and_single_lines() -> None:
    prog = parse_program("def rtde_control():\n  # int register offset\n0\nend\n")
    assert prog is not None and prog.int_register_offset == 0 and prog.path == []
    asm = ProgramAssembler()
    assert asm.feed(b'textmsg("hello")\n') is None
    assert asm.pending_lines() == ['textmsg("hello")']
