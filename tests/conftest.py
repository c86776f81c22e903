"""Fixtures shared by the test suites."""
import os
import re

import pytest

from aopredict.rtc.shm_tool import remove_loop


@pytest.fixture
def loop(request):
    """A loop name unique to this process and test; every segment ``aopredict.<loop>.*``
    is removed before and after the test."""
    name = re.sub(r"[^A-Za-z0-9_-]", "_", f"t{os.getpid()}_{request.node.name}")[:64]
    remove_loop(name)
    yield name
    remove_loop(name)
