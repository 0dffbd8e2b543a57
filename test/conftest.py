import os
from pathlib import Path

import pytest

# Keep the test suite's DDS traffic on this machine and in its own domain; MAVLink 2 dialect for pymavlink.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "42")
os.environ.setdefault("MAVLINK20", "1")
# torch must not spin-wait on this shared 2-core machine (set before torch is imported anywhere).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    return Path(os.environ.get("HI2GSLOC_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture
def shared_data() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        pytest.skip(f"shared data folder {d} is absent (set HI2GSLOC_DATA to run this test)")
    return d
