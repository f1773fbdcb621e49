"""Child-process bodies for tests/test_estimate_isolation.py, in a module that imports nothing heavy
(a child imports the module of the function it runs)."""

from __future__ import annotations

import os
import sys
from typing import Any


def modules_child(conn: Any, args: tuple[Any, ...]) -> None:
    """Send back this process's id, its parent's and the modules it has imported."""
    conn.send(("ok", (os.getpid(), os.getppid(), sorted(sys.modules))))
    conn.close()


def stalling_child(conn: Any, args: tuple[Any, ...]) -> None:
    """Beat three times (three frames tracked), then hang as a native loop would."""
    import time

    beats = args[-1]
    for _ in range(3):
        beats.value += 1
        time.sleep(0.05)
    time.sleep(120)
