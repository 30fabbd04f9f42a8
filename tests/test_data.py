"""Data readers: the real KITTI sample, trajectory files against evo's readers, bad input."""
import shutil

import numpy as np
import pytest
from evo.tools import file_interface

from lvo.data import kitti, trajectory as tj
from lvo.data.frames import encode_depth_png, read_depth_png
from lvo.data.tum import associate
from lvo.errors import InputError
from lvo.fileio import atomic_write_png
from lvo.geometry import se3


def test_kitti_mini_reader(kitti_mini):
    seq = kitti.KittiOdometrySequence(kitti_mini, "seq1")
    assert len(seq) == 51
    assert seq.camera == 0  # gray only
    assert np.isclose(seq.intrinsics.fx, 707.0912) and np.isclose(seq.intrinsics.cx, 601.8873)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (1226, 370)
    assert np.isclose(seq.calib["P1"][0, 3], -379.8145)
    gt = seq.ground_truth
    assert gt.poses.shape == (51, 4, 4) and np.allclose(gt.poses[0], np.eye(4), atol=1e-6)
    assert np.allclose(gt.timestamps, seq.times)
    f = seq[10]
    assert f.image.shape == (370, 1226, 3) and f.image.dtype == np.float32
    assert np.allclose(f.image[..., 0], f.image[..., 1])  # gray usable where colour is expected
    assert f.gray.shape == (370, 1226) and f.gray.dtype == np.uint8
    # the sequence covers about 60 m
    assert 40 < gt.path_lengths()[-1] < 80


def test_kitti_resize_scales_intrinsics(kitti_mini):
    seq = kitti.KittiOdometrySequence(kitti_mini, "seq1", size=(128, 416))
    f = seq[0]
    assert f.image.shape == (128, 416, 3) and f.gray.shape == (128, 416)
    assert np.isclose(f.intrinsics.fx, 707.0912 * 416 / 1226)
    assert np.isclose(f.intrinsics.cy, 183.1104 * 128 / 370)


def test_kitti_is_lazy(kitti_mini):
    seq = kitti.KittiOdometrySequence(kitti_mini, "seq1")
    assert not hasattr(seq, "frames")
    assert all(isinstance(p, type(seq.image_paths[0])) for p in seq.image_paths)


def _copy_seq(kitti_mini, tmp_path, n=5):
    root = tmp_path / "kitti"
    src = kitti_mini / "sequences" / "seq1"
    dst = root / "sequences" / "s"
    (dst / "image_0").mkdir(parents=True)
    for i in range(n):
        shutil.copy(src / "image_0" / f"{i:06d}.png", dst / "image_0")
    shutil.copy(src / "calib.txt", dst)
    (dst / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    (root / "poses").mkdir()
    lines = (kitti_mini / "poses" / "seq1.txt").read_text().splitlines()[:n]
    (root / "poses" / "s.txt").write_text("\n".join(lines) + "\n")
    return root, dst


def test_bad_calibration(kitti_mini, tmp_path):
    root, dst = _copy_seq(kitti_mini, tmp_path)
    (dst / "calib.txt").unlink()
    with pytest.raises(InputError, match="calib.txt"):
        kitti.KittiOdometrySequence(root, "s")
    (dst / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(InputError) as e:
        kitti.KittiOdometrySequence(root, "s")
    assert "calib.txt:1" in str(e.value) and "12" in str(e.value)
    (dst / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nP1: a b c d e f g h i j k l\n")
    with pytest.raises(InputError, match="calib.txt:2"):
        kitti.KittiOdometrySequence(root, "s")


def test_bad_pose_file_and_counts(kitti_mini, tmp_path):
    root, dst = _copy_seq(kitti_mini, tmp_path)
    pose = root / "poses" / "s.txt"
    lines = pose.read_text().splitlines()
    bad = lines.copy()
    bad[2] = " ".join(bad[2].split()[:11])
    pose.write_text("\n".join(bad) + "\n")
    with pytest.raises(InputError) as e:
        kitti.KittiOdometrySequence(root, "s")
    assert "s.txt:3" in str(e.value) and "found 11" in str(e.value)
    pose.write_text("\n".join(lines[:4]) + "\n")
    with pytest.raises(InputError, match="4 poses but 5 images"):
        kitti.KittiOdometrySequence(root, "s")
    pose.write_text("\n".join(lines) + "\n")
    (dst / "times.txt").write_text("0\n0.1\n")
    with pytest.raises(InputError, match="times.txt"):
        kitti.KittiOdometrySequence(root, "s")


def test_unreadable_png_and_missing_sequence(kitti_mini, tmp_path):
    root, dst = _copy_seq(kitti_mini, tmp_path)
    (dst / "image_0" / "000003.png").write_bytes(b"not a png")
    seq = kitti.KittiOdometrySequence(root, "s")
    with pytest.raises(InputError, match="000003.png"):
        seq[3]
    with pytest.raises(InputError, match="not found.*available: s"):
        kitti.KittiOdometrySequence(root, "09")


def _random_traj(n=30, with_time=True):
    rng = np.random.default_rng(3)
    poses = se3.chain(se3.vec_to_mat(rng.normal(0, 0.3, (n - 1, 6))))
    return tj.Trajectory(poses, 1000.0 + 0.1 * np.arange(n) if with_time else None)


def test_trajectory_round_trip_exact_and_evo_consistent(tmp_path):
    t = _random_traj()
    tj.write_kitti(tmp_path / "a.txt", t)
    back = tj.read_kitti(tmp_path / "a.txt")
    assert np.array_equal(back.poses[:, :3, :4], t.poses[:, :3, :4])
    evo_path = file_interface.read_kitti_poses_file(str(tmp_path / "a.txt"))
    assert np.allclose(np.array(evo_path.poses_se3), t.poses, atol=1e-15)

    tj.write_tum(tmp_path / "a.tum", t)
    back = tj.read_tum(tmp_path / "a.tum")
    assert np.array_equal(back.timestamps, t.timestamps)
    assert np.allclose(back.poses, t.poses, atol=1e-14)
    evo_traj = file_interface.read_tum_trajectory_file(str(tmp_path / "a.tum"))
    assert np.allclose(np.array(evo_traj.poses_se3), t.poses, atol=1e-12)
    assert np.array_equal(evo_traj.timestamps, t.timestamps)
    # and files written by evo read back with ours
    file_interface.write_tum_trajectory_file(str(tmp_path / "b.tum"), t.to_evo())
    assert np.allclose(tj.read_tum(tmp_path / "b.tum").poses, t.poses, atol=1e-12)


def test_reference_trajectory_files(trajectories_dir):
    gt = tj.read_kitti(trajectories_dir / "KITTI_00_gt.txt")
    assert len(gt) == 4541
    ref = file_interface.read_kitti_poses_file(str(trajectories_dir / "KITTI_00_gt.txt"))
    assert np.allclose(np.array(ref.poses_se3), gt.poses)
    desk = tj.read_tum(trajectories_dir / "fr2_desk_ORB.txt")
    assert len(desk) == 2893


def test_trajectory_bad_input(tmp_path):
    p = tmp_path / "x.tum"
    p.write_text("# comment\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="x.tum:3.*expected 8"):
        tj.read_tum(p)
    p.write_text("")
    with pytest.raises(InputError, match="no poses"):
        tj.read_tum(p)
    p.write_text("1 0 0 0 0 0 0 2\n")
    with pytest.raises(InputError, match="unit length"):
        tj.read_tum(p)
    with pytest.raises(InputError, match="not found"):
        tj.read_kitti(tmp_path / "none.txt")


def test_depth_png_round_trip(tmp_path):
    d = np.array([[0.0, 1.5], [80.25, 255.9]], dtype=np.float32)
    atomic_write_png(tmp_path / "d.png", encode_depth_png(d))
    back = read_depth_png(tmp_path / "d.png")
    assert np.allclose(back, d, atol=1 / 512)
    assert back[0, 0] == 0


def test_tum_association():
    a = np.array([0.0, 0.1, 0.2, 0.3])
    b = np.array([0.005, 0.098, 0.26, 0.301, 0.302])
    pairs = associate(a, b, max_diff=0.02)
    assert pairs == [(0, 0), (1, 1), (3, 3)]


def test_kitti_raw_drive(tmp_path, kitti_mini):
    import cv2

    date = tmp_path / "2011_09_26"
    img_dir = date / "2011_09_26_drive_0001_sync" / "image_02" / "data"
    img_dir.mkdir(parents=True)
    src = kitti_mini / "sequences" / "seq1" / "image_0"
    for i in range(3):
        g = cv2.imread(str(src / f"{i:06d}.png"))
        cv2.imwrite(str(img_dir / f"{i:010d}.png"), g)
    (img_dir.parent / "timestamps.txt").write_text(
        "2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.068330120\n2011-09-26 13:02:26.172072260\n")
    (date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\n"
        "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
        "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n")
    drives = kitti.find_raw_drives(tmp_path)
    assert drives == [(date, "2011_09_26_drive_0001_sync")]
    d = kitti.KittiRawDrive(date, "2011_09_26_drive_0001_sync", camera=2, size=(128, 416))
    assert len(d) == 3
    assert np.allclose(d.times, [0.0, 0.10394, 0.20768], atol=1e-4)
    f = d[1]
    assert f.image.shape == (128, 416, 3)
    assert np.isclose(f.intrinsics.fx, 721.5377 * 416 / 1226)
