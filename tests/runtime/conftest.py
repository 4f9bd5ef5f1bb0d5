"""Runtime tests see the package's log records: undo logger state that another CLI left behind.

``dtd-export``'s ``main()`` (export/cli.py) sets ``propagate = False`` on the ``dtd_runtime``
logger for the rest of the process, which hides warnings from ``caplog`` when the export tests
run first in the same session.
"""

from __future__ import annotations

import logging

import pytest


@pytest.fixture(autouse=True)
def _dtd_runtime_logs_propagate():
    logger = logging.getLogger("dtd_runtime")
    saved = logger.propagate
    logger.propagate = True
    yield
    logger.propagate = saved
