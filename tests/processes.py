"""Whether a process is still there, for tests that kill process trees."""

import os
import time
from pathlib import Path


def is_alive(pid: int) -> bool:
    """Whether ``pid`` runs; a killed child that nobody reaped yet (a zombie) counts as dead."""
    stat = Path(f"/proc/{pid}/stat")
    if stat.exists():
        return stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def wait_dead(pid: int, timeout: float = 5.0) -> bool:
    """Wait up to ``timeout`` seconds for ``pid`` to end (a grandchild is reaped by init, not
    at once); whether it did."""
    deadline = time.monotonic() + timeout
    while is_alive(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True
