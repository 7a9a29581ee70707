"""Reading a child process's stderr in tests (the daemon's log lines), bounded in time."""

from __future__ import annotations

import os
import select
import subprocess
import time


def read_stderr_until(proc: subprocess.Popen, until: str, timeout_s: float) -> list[str]:
    """The lines ``proc`` wrote to its stderr (a pipe) up to the first that contains
    ``until``; AssertionError with the last 20 lines if it does not come within
    ``timeout_s`` (wall s) or the pipe closes first."""
    assert proc.stderr is not None  # the callers start proc with stderr=subprocess.PIPE
    fd = proc.stderr.fileno()
    os.set_blocking(fd, False)
    buf, lines = b"", []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        r, _, _ = select.select([fd], [], [], 0.2)
        if r:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            buf += chunk
            *done, buf = buf.split(b"\n")
            lines += [d.decode(errors="replace") for d in done]
            if any(until in ln for ln in lines):
                return lines
    raise AssertionError(f"the daemon never said {until!r}:\n" + "\n".join(lines[-20:]))
