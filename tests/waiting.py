"""The tests' one way to wait: poll a condition until it holds, with a deadline.

The deadline only bounds how long a broken test can hang; a wait that succeeds returns as soon as the
condition holds, so deadlines are generous (the suite must pass on a loaded 2-core machine, load 4+).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
DEADLINE = 30.0


def wait_for(cond: Callable[[], T], timeout: float = DEADLINE, what: str = "condition", step: float = 0.02) -> T:
    """``cond()``'s first truthy value; AssertionError naming ``what`` if there is none within ``timeout``
    seconds (the condition is checked once more at the deadline)."""
    end = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(step)
