"""Test isolation: ROS traffic stays on this machine and in this test process's own domain."""
import os
import pathlib

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
# A distinct domain per test process (pytest-xdist workers and parallel CI jobs included).
os.environ['ROS_DOMAIN_ID'] = str(1 + os.getpid() % 100)

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / 'shared' / 'data'
PLANT_PLY = SHARED_DATA / 'splats' / 'plant.ply'
ICL_DIR = SHARED_DATA / 'icl_livingroom1'


def pytest_configure(config):
    config.addinivalue_line('markers', 'slow: end-to-end or long runs (still run in CI)')
    config.addinivalue_line('markers', 'ros: needs rclpy and a working DDS')


@pytest.fixture(scope='session')
def plant_ply():
    if not PLANT_PLY.exists():
        pytest.skip(f'real splat not found at {PLANT_PLY}')
    return PLANT_PLY


@pytest.fixture(scope='session')
def plant_map(plant_ply):
    from semsafe_ros.map import read_ply
    return read_ply(plant_ply)


@pytest.fixture(scope='session')
def icl_dir():
    if not ICL_DIR.exists():
        pytest.skip(f'ICL living-room frames not found at {ICL_DIR}')
    return ICL_DIR


@pytest.fixture(scope='module')
def one_torch_thread():
    """One intra-op torch thread while a module's tests run: on shared cores torch's OpenMP
    pool waits on descheduled threads (10x slower here); restored afterwards.
    Use with ``pytestmark = pytest.mark.usefixtures('one_torch_thread')``."""
    torch = pytest.importorskip('torch')
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
