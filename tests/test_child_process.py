"""The child process helper (clipmesh.worker.child): its log tail, its reader, how it ends.

Real child processes, this interpreter running small scripts; no bpy, no torch.
"""

import json
import logging
import os
import signal
import sys
import time

import pytest
from processes import is_alive, wait_dead

from clipmesh.worker.child import ChildProcess

POSIX = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals and process groups")


def _python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_tail_keeps_the_last_lines_and_every_line_is_handed_on():
    lines = []
    code = (
        "import sys\n"
        "for i in range(10): print('line', i)\n"
        "sys.stdout.buffer.write(b'crlf\\r\\n\\xff bad byte\\nno line end')\n"
    )
    child = ChildProcess(_python(code), tail=3, on_line=lines.append)
    assert child.wait(30) == 0
    assert child.wait_output(10)
    expected = [f"line {i}" for i in range(10)] + ["crlf", "\ufffd bad byte", "no line end"]
    assert lines == expected
    assert child.tail() == expected[-3:]
    assert child.tail(2) == expected[-2:] and child.tail(0) == []
    child.close()


def test_a_flood_of_output_is_drained_and_the_tail_stays_short():
    # Far more than a pipe holds: a child whose pipe nobody read would block for good.
    count = 200_000
    seen = []
    code = f"import sys\nsys.stdout.writelines(f'{{i}}\\n' for i in range({count}))\n"
    child = ChildProcess(_python(code), tail=5, on_line=seen.append)
    assert child.wait(60) == 0
    assert child.wait_output(10)
    assert len(seen) == count and seen[:2] == ["0", "1"] and seen[-1] == str(count - 1)
    assert child.tail() == [str(i) for i in range(count - 5, count)]
    child.close()


def test_pipes_leave_stdin_and_stdout_to_the_caller_and_read_stderr():
    code = (
        "import sys\n"
        "data = sys.stdin.buffer.read()\n"
        "sys.stdout.buffer.write(data[::-1])\n"
        "print('log: got', len(data), file=sys.stderr)\n"
    )
    child = ChildProcess(_python(code), pipes=True)
    child.stdin.write(b"frame")
    child.stdin.close()
    assert child.stdout.read() == b"emarf"
    assert child.wait(30) == 0 and child.wait_output(10)
    assert child.tail() == ["log: got 5"]
    child.close()


def test_without_pipes_stderr_joins_the_lines_and_stdin_is_empty():
    code = "import sys\nprint(repr(sys.stdin.read()))\nprint('to stderr', file=sys.stderr)"
    child = ChildProcess(_python(code))
    assert child.stdin is None and child.stdout is None
    assert child.wait(30) == 0 and child.wait_output(10)
    assert child.tail() == ["''", "to stderr"]
    child.close()


def test_a_failing_line_handler_does_not_stop_the_reading(caplog):
    def handler(line):
        if line == "1":
            raise ValueError("boom")

    child = ChildProcess(_python("for i in range(3): print(i)"), on_line=handler)
    assert child.wait(30) == 0 and child.wait_output(10)
    assert child.tail() == ["0", "1", "2"]
    assert "line handler" in caplog.text
    child.close()


def test_a_program_that_is_not_there(tmp_path):
    with pytest.raises(OSError):
        ChildProcess([str(tmp_path / "no" / "python")])


def test_stop_closes_stdin_first():
    # A child that ends when its input does: no signal needed.
    child = ChildProcess(_python("import sys; sys.stdin.buffer.read()"), pipes=True)
    started = time.monotonic()
    assert child.stop(exit_grace=30, terminate_grace=30) == 0
    assert time.monotonic() - started < 10
    child.close()


@POSIX
def test_stop_terminates_then_kills_a_child_that_does_not_listen(caplog):
    code = (
        "import signal, sys, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "print('ready', file=sys.stderr, flush=True)\n"
        "time.sleep(120)\n"
    )
    child = ChildProcess(_python(code), pipes=True)
    deadline = time.monotonic() + 30
    while child.tail() != ["ready"]:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    started = time.monotonic()
    with caplog.at_level(logging.INFO, logger="clipmesh.worker.child"):
        assert child.stop(exit_grace=0.3, terminate_grace=0.3) == -signal.SIGKILL
    assert time.monotonic() - started < 5
    assert not is_alive(child.pid)
    child.close()
    assert f"pid {child.pid} still runs 0.3 s after SIGTERM; killing it" in caplog.messages


@POSIX
def test_stop_without_grace_kills_at_once_and_says_so(caplog):
    """A forced close (no grace) neither sends SIGTERM nor claims the child ignored one."""
    child = ChildProcess(_python("import time; time.sleep(120)"), pipes=True)
    with caplog.at_level(logging.INFO, logger="clipmesh.worker.child"):
        assert child.stop(exit_grace=0.0, terminate_grace=0.0) == -signal.SIGKILL
    child.close()
    assert caplog.messages == [f"pid {child.pid} killed at once (given no time to finish)"]


GRANDCHILD = """
import json, subprocess, sys, time
grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
print(json.dumps([grandchild.pid]), flush=True)
time.sleep(120)
"""


def _start_with_grandchild(own_group: bool) -> tuple[ChildProcess, int]:
    child = ChildProcess(_python(GRANDCHILD), own_group=own_group)
    deadline = time.monotonic() + 30
    while not child.tail():
        assert time.monotonic() < deadline and child.returncode is None
        time.sleep(0.02)
    (grandchild,) = json.loads(child.tail()[0])
    assert is_alive(child.pid) and is_alive(grandchild)
    return child, grandchild


@POSIX
def test_kill_of_its_own_group_ends_what_it_started():
    child, grandchild = _start_with_grandchild(own_group=True)
    started = time.monotonic()
    child.kill()
    assert child.wait(5) == -signal.SIGKILL
    assert wait_dead(grandchild)
    # The grandchild held the pipe too; with it gone the reader sees the end.
    assert child.wait_output(5)
    assert time.monotonic() - started < 5
    child.close()


@POSIX
def test_kill_without_a_group_ends_only_the_child():
    child, grandchild = _start_with_grandchild(own_group=False)
    try:
        child.kill()
        assert child.wait(5) == -signal.SIGKILL
        assert is_alive(grandchild)
        # The grandchild still holds the pipe: close() must not wait for the reader for good.
        started = time.monotonic()
        child.close()
        assert time.monotonic() - started < 5 and not child.output_ended
    finally:
        os.kill(grandchild, signal.SIGKILL)
    assert wait_dead(grandchild)
