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


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """Synthetic sequences 09 (with a 90-degree turn) and 10, 80 frames at 128x416."""
    from lvo.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("synth")
    write_synthetic_dataset(root, [9, 10], frames=80, height=128, width=416, texture="normal",
                            lighting="normal", seed=0, progress=False)
    return root
