"""Shared fixtures: the real sample data in ../shared, the synthetic world.

Tests that read ``../shared/data`` are marked ``data`` (automatically, through the fixtures below).
Without ``../shared`` they skip, unless ``LVO_REQUIRE_DATA=1`` (CI sets it): then they fail, so a
CI run can never pass by skipping the real-data tests.
"""
import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
KITTI_MINI = SHARED / "data" / "kitti_mini"
TUM_MINI = SHARED / "data" / "tum_mini" / "rgbd_dataset_freiburg1_rpy"
TRAJECTORIES = SHARED / "data" / "trajectories"
DATA_FIXTURES = {"shared_dir", "kitti_mini", "tum_mini", "trajectories_dir", "kitti_eval"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if DATA_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.data)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "data").is_dir():
        if os.environ.get("LVO_REQUIRE_DATA") == "1":
            pytest.fail(f"LVO_REQUIRE_DATA=1 but the sample data is not at {SHARED / 'data'}")
        pytest.skip("../shared is not beside the checkout")
    return SHARED


@pytest.fixture(scope="session")
def kitti_mini(shared_dir) -> Path:
    return KITTI_MINI


@pytest.fixture(scope="session")
def tum_mini(shared_dir) -> Path:
    return TUM_MINI


@pytest.fixture(scope="session")
def kitti_eval(shared_dir) -> Path:
    return shared_dir / "data" / "kitti_eval"


@pytest.fixture(scope="session")
def trajectories_dir(shared_dir) -> Path:
    return TRAJECTORIES


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """Synthetic sequences 09 (with a 90-degree turn) and 10, 80 frames at 128x416."""
    from lvo.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, [9, 10], frames=80, height=128, width=416, texture="normal",
                            lighting="normal", seed=0, progress=False)
    return root
