"""Shared pytest configuration.

Helpers shared by the test modules live in plain modules beside this file (``tests/waiting.py``:
``wait_for``), imported by name: conftest files are not meant to be imported (pytest drops ``conftest``
from ``sys.modules`` for each directory's own one)."""

import sys
from pathlib import Path

# Let test modules import helpers from sibling test files (e.g. ``from test_filter import heightfield_solid``).
for sub in ("core", "hardware", "app", "."):
    p = str(Path(__file__).parent / sub)
    if p not in sys.path:
        sys.path.insert(0, p)
