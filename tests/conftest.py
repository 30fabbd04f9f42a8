from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
KITTI_MINI = SHARED / "data" / "kitti_mini"
TRAJECTORIES = SHARED / "data" / "trajectories"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is not beside the checkout")
    return SHARED


@pytest.fixture(scope="session")
def kitti_mini(shared_dir) -> Path:
    return KITTI_MINI


@pytest.fixture(scope="session")
def trajectories_dir(shared_dir) -> Path:
    return TRAJECTORIES
