"""The built-in fake devices by kind: ``touchreg sensor KIND:fake`` and ``touchreg serve --ft KIND:fake`` start one."""

from __future__ import annotations

from .fake_ft300 import FakeAsciiDevice, FakeFT300, start_fake_serial
from .fake_netft import FakeNetFT


def start_fake(kind: str) -> FakeFT300 | FakeAsciiDevice | FakeNetFT:
    """Start a fake ``robotiq`` (FT 300) or ``ascii`` device on a pseudo-terminal, or a ``netft`` on loopback UDP;
    its ``url`` is what follows ``KIND:`` in a spec."""
    if kind == "netft":
        return FakeNetFT().start()
    return start_fake_serial(kind)
