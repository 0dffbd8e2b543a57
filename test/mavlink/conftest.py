import threading
import time

import pytest


@pytest.fixture(autouse=True)
def no_link_threads_left():
    """Every test must close its links: no MAVLink I/O thread may outlive it."""
    yield
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        alive = [t for t in threading.enumerate() if t.name == "mavlink-link" and t.is_alive()]
        if not alive:
            return
        time.sleep(0.02)
    pytest.fail(f"{len(alive)} MAVLink link thread(s) still running after the test")
