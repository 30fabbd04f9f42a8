"""The input layer: every layout read back against an independent reference, undistortion, and
every bad calibration, size, timestamp or layout refused before a frame is processed."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation, Slerp

from lvo.data import source as src_mod
from lvo.data.calibration import CameraCalibration, read_camera_yaml, write_camera_yaml
from lvo.data.kitti import KittiOdometrySequence, KittiRawDrive
from lvo.data.source import FrameSelection, SequenceSource, open_input
from lvo.data.tum import TumRgbdSequence
from lvo.errors import InputError
from lvo.geometry.camera import Undistorter

SEQ1_K = (707.0912, 707.0912, 601.8873, 183.1104)  # calib.txt P0 of the KITTI sample
SEQ1_SIZE = (1226, 370)


@pytest.fixture(scope="module")
def kitti_seq(kitti_mini):
    return KittiOdometrySequence(kitti_mini, "seq1", load_depth=False)


@pytest.fixture(scope="module")
def tum_dir(shared_dir) -> Path:
    return shared_dir / "data" / "tum_mini" / "rgbd_dataset_freiburg1_rpy"


def _link(src: Path, dst: Path) -> None:
    """Hard link where the file system allows (fast), else copy."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy(src, dst)


def _seq1_calibration(**extra) -> CameraCalibration:
    fx, fy, cx, cy = SEQ1_K
    return CameraCalibration(fx, fy, cx, cy, *SEQ1_SIZE, **extra)


def _image_folder(kitti_mini, folder: Path, n: int | None = None, fps: float | None = 10.0) -> Path:
    images = sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))[:n]
    folder.mkdir(parents=True)
    for p in images:
        _link(p, folder / p.name)
    write_camera_yaml(folder / "camera.yaml", _seq1_calibration(fps=fps))
    return folder


def _video(kitti_mini, path: Path) -> Path:
    images = sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, SEQ1_SIZE, True)
    assert w.isOpened()
    for p in images:
        w.write(cv2.imread(str(p)))
    w.release()
    write_camera_yaml(path.with_suffix(".yaml"), _seq1_calibration())
    return path


# --------------------------------------------------------------------------- KITTI odometry through open_input
def test_open_input_reads_kitti_odometry_as_the_sequence_reader(kitti_mini, kitti_seq):
    src = open_input(kitti_mini / "sequences" / "seq1")
    assert isinstance(src, KittiOdometrySequence) and isinstance(src, SequenceSource)
    assert len(src) == 51 and src.name == "seq1"
    assert np.array_equal(src.times, kitti_seq.times)
    assert np.array_equal(src.ground_truth.poses, kitti_seq.ground_truth.poses)
    assert np.array_equal(src[7].image, kitti_seq[7].image) and src[7].intrinsics == kitti_seq.intrinsics
    # stride / start / end: frames re-indexed, times and ground truth follow (KITTI: first pose identity)
    sel = open_input(kitti_mini / "sequences" / "seq1", stride=3, start=4, end=20)
    assert isinstance(sel, FrameSelection)
    idx = list(range(4, 20, 3))
    assert len(sel) == len(idx) and np.array_equal(sel.times, kitti_seq.times[idx])
    f = sel[2]
    assert f.index == 2 and np.array_equal(f.gray, kitti_seq[idx[2]].gray)
    gt = kitti_seq.ground_truth.poses
    expected = np.linalg.inv(gt[idx[0]]) @ gt[idx]
    assert np.allclose(sel.ground_truth.poses, expected, atol=1e-12)
    assert np.allclose(sel.ground_truth.poses[0], np.eye(4), atol=1e-12)
    with pytest.raises(InputError, match="--stride"):
        open_input(kitti_mini / "sequences" / "seq1", stride=0)
    with pytest.raises(InputError, match="--end"):
        open_input(kitti_mini / "sequences" / "seq1", start=5, end=5)
    with pytest.raises(InputError, match="past the last frame"):
        open_input(kitti_mini / "sequences" / "seq1", start=51)
    with pytest.raises(InputError, match="KITTI odometry root"):
        open_input(kitti_mini)
    with pytest.raises(InputError, match="rectified"):
        open_input(kitti_mini / "sequences" / "seq1", camera=_seq1_calibration())


# --------------------------------------------------------------------------- (a) image folder and video
def test_image_folder_gives_the_kitti_frames(kitti_mini, kitti_seq, tmp_path):
    folder = _image_folder(kitti_mini, tmp_path / "frames")
    src = open_input(folder)
    assert src.layout == "images" and len(src) == 51
    assert src.intrinsics == kitti_seq.intrinsics  # no distortion: the YAML's K as it is
    assert np.allclose(src.times, np.arange(51) * 0.1)  # fps: 10 in the YAML
    for i in (0, 25, 50):
        a, b = src[i], kitti_seq[i]
        assert np.array_equal(a.image, b.image) and np.array_equal(a.gray, b.gray)
        assert a.intrinsics == b.intrinsics and a.index == i


def test_video_gives_the_kitti_frames_within_compression(kitti_mini, kitti_seq, tmp_path):
    video = _video(kitti_mini, tmp_path / "seq1.mp4")
    src = open_input(video)  # seq1.yaml beside it
    assert src.layout == "video" and len(src) == 51
    assert src.intrinsics == kitti_seq.intrinsics
    assert np.allclose(src.times, np.arange(51) * 0.1, atol=1e-6)
    errs = []
    for i in range(0, 51, 5):
        a = src[i].gray.astype(np.float64)
        b = kitti_seq[i].gray.astype(np.float64)
        errs.append(np.abs(a - b).mean())
        psnr = 10 * np.log10(255.0 ** 2 / np.mean((a - b) ** 2))
        assert psnr > 30.0, (i, psnr)
    # MPEG-4 part 2 at OpenCV's default quality: measured 3.0 grey levels mean absolute error
    assert max(errs) < 4.5
    # a backwards jump reopens the stream and decodes the same frame
    late, early = src[40].gray, src[3].gray
    assert np.array_equal(src[40].gray, late) and np.array_equal(src[3].gray, early)
    with pytest.raises(InputError, match="no camera calibration"):
        video.with_suffix(".yaml").unlink()
        open_input(video)


def test_folder_and_video_give_the_kitti_trajectory(kitti_mini, kitti_seq, tmp_path):
    """The geometry-only pipeline over the first 25 frames: the image folder reproduces the
    KITTI-layout trajectory exactly; the video, whose frames differ by compression noise, comes
    within 1 % of the path of it (measured: Sim(3) ATE 0.078 m against the KITTI-layout run over
    28.6 m; against the ground truth 0.150 m for the video, 0.062 m for the KITTI layout; over all
    51 frames 0.077 m between them, 0.180 m and 0.189 m against the ground truth)."""
    from lvo import pipeline as vo
    from lvo.eval.ate import ate

    n = 25
    folder = open_input(_image_folder(kitti_mini, tmp_path / "frames", n=n))
    video = open_input(_video(kitti_mini, tmp_path / "seq1.mp4"), end=n)
    ref = vo.run_sequence(kitti_seq, None, vo.RunConfig(), max_frames=n, progress=False)
    same = vo.run_sequence(folder, None, vo.RunConfig(), progress=False)
    assert np.array_equal(same.optimized.poses, ref.optimized.poses)
    vid = vo.run_sequence(video, None, vo.RunConfig(), progress=False)
    path = kitti_seq.ground_truth.path_lengths()[n - 1]
    assert vid.stats["frames_lost"] == 0
    assert ate(ref.optimized, vid.optimized, align="sim3")["rmse"] < 0.01 * path
    assert ate(ref.ground_truth, vid.optimized, align="sim3")["rmse"] < 0.01 * path


# --------------------------------------------------------------------------- (b) EuRoC
def _twist_pose(T0, xi, t):
    """T0 @ expm(t * xi^): a constant-twist trajectory, exact at any t (scipy, not lvo)."""
    w, v = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return T0 @ scipy.linalg.expm(t * M)


def test_fake_euroc_layout(kitti_mini, tmp_path):
    seq = tmp_path / "MH_00_fake"
    cam = seq / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    images = sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))[:6]
    t0 = 1403636579763555584
    stamps = [t0 + k * 50_000_000 for k in range(6)]  # 20 Hz
    lines = ["#timestamp [ns],filename"]
    for s, p in zip(stamps, images):
        _link(p, cam / "data" / f"{s}.png")
        lines.append(f"{s},{s}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    T_BS = np.eye(4)
    T_BS[:3, :3] = Rotation.from_euler("zyx", [90, 2, -1], degrees=True).as_matrix()
    T_BS[:3, 3] = [-0.0216, -0.0647, 0.0098]
    fx, fy, cx, cy = SEQ1_K
    (cam / "sensor.yaml").write_text(
        "sensor_type: camera\ncomment: fake cam0\nT_BS:\n  cols: 4\n  rows: 4\n  data: ["
        + ", ".join(repr(float(v)) for v in T_BS.ravel()) + "]\nrate_hz: 20\nresolution: [1226, 370]\n"
        f"camera_model: pinhole\nintrinsics: [{fx}, {fy}, {cx}, {cy}]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [-0.05, 0.01, 0.0002, -0.0001]\n")
    # ground truth at 200 Hz from 0.0413 s after the first frame: frame 0 has none within 0.02 s
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_euler("xyz", [5, -10, 30], degrees=True).as_matrix()
    T0[:3, 3] = [4.6, -1.8, 0.8]
    xi = np.array([0.1, -0.2, 0.3, 0.8, 0.1, -0.05])
    gt_dir = seq / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir()
    rows = [("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
             "v_RS_R_x, v_RS_R_y, v_RS_R_z, b_w_x, b_w_y, b_w_z, b_a_x, b_a_y, b_a_z")]
    for k in range(60):
        t_ns = t0 + 40_000_000 + k * 5_000_000 + 1_300_000  # not on the camera's clock ticks
        T = _twist_pose(T0, xi, (t_ns - t0) / 1e9)
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
        rows.append(",".join([str(t_ns), *(repr(float(v)) for v in T[:3, 3]), repr(float(q[3])),
                              *(repr(float(v)) for v in q[:3]),
                              *["0"] * 9]))
    (gt_dir / "data.csv").write_text("\n".join(rows) + "\n")

    src = open_input(seq)
    assert src.layout == "euroc" and len(src) == 6 and src.name == "MH_00_fake"
    assert np.allclose(src.times, np.array(stamps) / 1e9)
    assert src.calibration.distortion == (-0.05, 0.01, 0.0002, -0.0001)
    assert src.intrinsics != src.calibration.intrinsics  # undistorted: a new pinhole K
    gt = src.ground_truth
    assert list(gt.meta["frames"]) == [1, 2, 3, 4, 5]
    for k, i in enumerate(gt.meta["frames"]):
        expected = _twist_pose(T0, xi, (stamps[i] - t0) / 1e9) @ T_BS
        assert np.allclose(gt.poses[k], expected, atol=1e-6), i
    # the same with mav0/ given directly, and a stride that keeps frames 1, 3, 5
    sel = open_input(seq / "mav0", stride=2, start=1)
    assert list(sel.ground_truth.meta["frames"]) == [0, 1, 2]
    assert np.allclose(sel.ground_truth.poses, gt.poses[[0, 2, 4]])
    with pytest.raises(InputError, match="cam1"):
        open_input(seq, camera_name="cam1")
    # unsorted image list
    csv = (cam / "data.csv").read_text().splitlines()
    csv[2], csv[3] = csv[3], csv[2]
    (cam / "data.csv").write_text("\n".join(csv) + "\n")
    with pytest.raises(InputError, match=r"data\.csv:4.*not strictly increasing"):
        open_input(seq)


# --------------------------------------------------------------------------- (b) KITTI raw with oxts
CALIB_IMU_TO_VELO = ("R: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 "
                     "2.024406e-03 1.482454e-02 9.998881e-01\nT: -8.086759e-01 3.195559e-01 -7.997231e-01\n")
CALIB_VELO_TO_CAM = ("R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 "
                     "9.998621e-01 7.523790e-03 1.480755e-02\nT: -4.069766e-03 -7.631618e-02 -2.717806e-01\n")
R_RECT_00 = ("9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
             "7.402527e-03 4.351614e-03 9.999631e-01")
P_RECT_02 = ("7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
             "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03")


def _rigid(text: str) -> np.ndarray:
    vals = {k: np.array(v.split(), float) for k, v in (ln.split(":") for ln in text.strip().splitlines())}
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = vals["R"].reshape(3, 3), vals["T"]
    return T


def _fake_raw_drive(kitti_mini, root: Path, imu_poses: np.ndarray, lat0: float) -> Path:
    date = root / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    (drive / "image_02" / "data").mkdir(parents=True)
    (drive / "oxts" / "data").mkdir(parents=True)
    images = sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))[: len(imu_poses)]
    for k, p in enumerate(images):
        _link(p, drive / "image_02" / "data" / f"{k:010d}.png")
    (drive / "image_02" / "timestamps.txt").write_text(
        "".join(f"2011-09-26 13:02:{25 + k // 10:02d}.{(k % 10) * 103_000_000 + 964389:09d}\n"
                for k in range(len(imu_poses))))
    (date / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\nR_rect_00: {R_RECT_00}\nP_rect_02: {P_RECT_02}\n")
    (date / "calib_imu_to_velo.txt").write_text("calib_time: 25-May-2012 16:47:16\n" + CALIB_IMU_TO_VELO)
    (date / "calib_velo_to_cam.txt").write_text("calib_time: 15-Mar-2012 11:37:16\n" + CALIB_VELO_TO_CAM)
    # inverse Mercator (scale of the first latitude), written independently of the reader
    er = 6378137.0
    s = np.cos(np.radians(lat0))
    for k, T in enumerate(imu_poses):
        x, y, alt = T[:3, 3]
        lon = np.degrees(x / (s * er))
        lat = np.degrees(2 * np.arctan(np.exp(y / (s * er)))) - 90.0
        yaw, pitch, roll = Rotation.from_matrix(T[:3, :3]).as_euler("ZYX")  # R = Rz(yaw) Ry(pitch) Rx(roll)
        vals = [lat, lon, alt, roll, pitch, yaw] + [0.0] * 24
        (drive / "oxts" / "data" / f"{k:010d}.txt").write_text(" ".join(repr(float(v)) for v in vals) + "\n")
    return drive


def test_fake_kitti_raw_drive_with_oxts(kitti_mini, tmp_path):
    lat0 = 49.011
    er = 6378137.0
    s = np.cos(np.radians(lat0))
    origin = np.array([s * er * np.radians(8.43), s * er * np.log(np.tan(np.radians(90 + lat0) / 2)), 112.0])
    rng = np.random.default_rng(4)
    imu = []
    for k in range(5):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("ZYX", [0.6 + 0.05 * k, 0.01 * k, -0.02 + 0.01 * k]).as_matrix()
        T[:3, 3] = origin + np.array([1.1 * k, 0.4 * k, 0.02 * k]) + rng.normal(0, 0.01, 3)
        imu.append(T)
    imu = np.array(imu)
    drive = _fake_raw_drive(kitti_mini, tmp_path, imu, lat0)
    src = open_input(drive)
    assert isinstance(src, KittiRawDrive) and src.layout == "kitti_raw" and len(src) == 5
    assert np.allclose(np.diff(src.times), 0.103, atol=1e-6)
    assert np.isclose(src[0].intrinsics.fx, 721.5377)
    # expected camera poses: T_cam_imu from the calibration files as the devkit composes them
    P = np.array(P_RECT_02.split(), float).reshape(3, 4)
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.inv(P[:, :3]) @ P[:, 3]
    R_rect = np.eye(4)
    R_rect[:3, :3] = np.array(R_RECT_00.split(), float).reshape(3, 3)
    T_cam_imu = offset @ R_rect @ _rigid(CALIB_VELO_TO_CAM) @ _rigid(CALIB_IMU_TO_VELO)
    cam = imu @ np.linalg.inv(T_cam_imu)
    expected = np.linalg.inv(cam[0]) @ cam
    gt = src.ground_truth
    assert np.allclose(gt.poses[0], np.eye(4), atol=1e-12)
    assert np.allclose(gt.poses[:, :3, 3], expected[:, :3, 3], atol=2e-3)  # mm: lat/lon round trip
    assert np.allclose(gt.poses[:, :3, :3], expected[:, :3, :3], atol=1e-9)
    # the files the conversion needs are checked when the drive opens
    packet = drive / "oxts" / "data" / "0000000004.txt"
    saved = packet.read_text()
    packet.unlink()
    with pytest.raises(InputError, match="4 oxts packets but 5 images"):
        open_input(drive)
    packet.write_text(saved)
    (drive.parent / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(InputError, match="calibration file not found") as e:
        open_input(drive)
    assert e.value.path.endswith("calib_imu_to_velo.txt")


def test_kitti_raw_forward_motion_is_camera_z(kitti_mini, tmp_path):
    """The IMU (x forward, z up) driving 2 m straight ahead moves the camera (z forward) 2 m along z."""
    lat0 = 49.0
    er = 6378137.0
    s = np.cos(np.radians(lat0))
    origin = np.array([0.0, s * er * np.log(np.tan(np.radians(90 + lat0) / 2)), 100.0])
    imu = np.tile(np.eye(4), (3, 1, 1))
    yaw = 0.3
    imu[:, :3, :3] = Rotation.from_euler("Z", yaw).as_matrix()
    for k in range(3):
        imu[k, :3, 3] = origin + 2.0 * k * np.array([np.cos(yaw), np.sin(yaw), 0.0])
    gt = open_input(_fake_raw_drive(kitti_mini, tmp_path, imu, lat0)).ground_truth
    assert np.allclose(gt.poses[2, :3, 3], [0, 0, 4.0], atol=0.1)  # calibration rotations are within ~1 deg


# --------------------------------------------------------------------------- (c) ROS bags
def _ros_stamp(ts, t_ns):
    Time = ts.types["builtin_interfaces/msg/Time"]
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _write_ros2_bag(path: Path, kitti_mini, n: int = 5, stamps: list[int] | None = None,
                    sizes: dict[int, tuple[int, int]] | None = None) -> list[int]:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    Info = ts.types["sensor_msgs/msg/CameraInfo"]
    Header = ts.types["std_msgs/msg/Header"]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    fx, fy, cx, cy = SEQ1_K
    K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0])
    images = sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))[:n]
    if stamps is None:
        stamps = [1_600_000_000_000_000_000 + k * 100_000_000 + 7 for k in range(n)]
    record = [1_600_000_000_000_000_000 + k * 100_000_000 + 3_000_000 for k in range(n)]  # recorded 3 ms later
    with Writer(path, version=8) as w:
        c_raw = w.add_connection("/cam/image_raw", Image.__msgtype__, typestore=ts)
        c_png = w.add_connection("/cam/image_raw/compressed", Compressed.__msgtype__, typestore=ts)
        c_info = w.add_connection("/cam/camera_info", Info.__msgtype__, typestore=ts)
        for k, (t, rec, p) in enumerate(zip(stamps, record, images)):
            gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if sizes and k in sizes:
                gray = cv2.resize(gray, sizes[k])
            h, wd = gray.shape
            hdr = Header(stamp=_ros_stamp(ts, t), frame_id="cam")
            info = Info(header=hdr, height=h, width=wd, distortion_model="plumb_bob", d=np.zeros(5), k=K,
                        r=np.eye(3).ravel(), p=np.concatenate([K.reshape(3, 3), np.zeros((3, 1))], 1).ravel(),
                        binning_x=0, binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0,
                                                          do_rectify=False))
            w.write(c_info, rec, ts.serialize_cdr(info, Info.__msgtype__))
            raw = Image(header=hdr, height=h, width=wd, encoding="mono8", is_bigendian=0, step=wd,
                        data=gray.ravel())
            w.write(c_raw, rec, ts.serialize_cdr(raw, Image.__msgtype__))
            png = Compressed(header=hdr, format="mono8; png compressed", data=np.frombuffer(
                cv2.imencode(".png", gray)[1].tobytes(), np.uint8))
            w.write(c_png, rec, ts.serialize_cdr(png, Compressed.__msgtype__))
    return stamps


def test_ros2_bag_raw_and_compressed(kitti_mini, kitti_seq, tmp_path):
    bag = tmp_path / "seq1_bag"
    stamps = _write_ros2_bag(bag, kitti_mini)
    with pytest.raises(InputError, match="several image topics.*/cam/image_raw.*compressed"):
        open_input(bag)
    for topic in ("/cam/image_raw", "/cam/image_raw/compressed"):
        src = open_input(bag, topic=topic)
        assert src.layout == "rosbag" and len(src) == 5
        assert np.allclose(src.times, np.array(stamps) / 1e9, rtol=0, atol=1e-9)  # header stamps
        assert src.intrinsics == kitti_seq.intrinsics  # from /cam/camera_info
        for i in (4, 0, 2):  # any order
            assert np.array_equal(src[i].gray, kitti_seq[i].gray), (topic, i)
            assert np.array_equal(src[i].image, kitti_seq[i].image)
        src.close()
    with pytest.raises(InputError, match="no image topic '/nope'"):
        open_input(bag, topic="/nope")
    # a camera file replaces camera_info
    other = CameraCalibration(700.0, 700.0, 600.0, 180.0, *SEQ1_SIZE)
    assert open_input(bag, topic="/cam/image_raw", camera=other).intrinsics.fx == 700.0
    # refused before any frame: header stamps out of order, mixed sizes
    swapped = stamps.copy()
    swapped[2], swapped[3] = swapped[3], swapped[2]
    _write_ros2_bag(tmp_path / "unsorted", kitti_mini, stamps=swapped)
    with pytest.raises(InputError, match="not strictly increasing on /cam/image_raw: message 3") as e:
        open_input(tmp_path / "unsorted", topic="/cam/image_raw")
    assert e.value.path.endswith("unsorted")
    _write_ros2_bag(tmp_path / "mixed", kitti_mini, sizes={1: (613, 185)})
    for topic in ("/cam/image_raw", "/cam/image_raw/compressed"):
        with pytest.raises(InputError, match=f"mixed image sizes on {topic}: message 1 is 613x185"):
            open_input(tmp_path / "mixed", topic=topic)


def test_ros1_bag_bgr8(kitti_mini, kitti_seq, tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Image = ts.types["sensor_msgs/msg/Image"]
    Header = ts.types["std_msgs/msg/Header"]
    images = sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))[:3]
    bag = tmp_path / "seq1.bag"
    with Writer(bag) as w:
        conn = w.add_connection("/camera/image", Image.__msgtype__, typestore=ts)
        for k, p in enumerate(images):
            bgr = cv2.imread(str(p))
            t = 1_500_000_000_000_000_000 + k * 100_000_000
            msg = Image(header=Header(seq=k, stamp=_ros_stamp(ts, t), frame_id="cam"), height=bgr.shape[0],
                        width=bgr.shape[1], encoding="bgr8", is_bigendian=0, step=bgr.shape[1] * 3, data=bgr.ravel())
            w.write(conn, t, ts.serialize_ros1(msg, Image.__msgtype__))
    with pytest.raises(InputError, match="no camera_info.*--camera"):
        open_input(bag)
    src = open_input(bag, camera=_seq1_calibration())
    assert len(src) == 3 and np.allclose(np.diff(src.times), 0.1)
    assert np.array_equal(src[1].image, kitti_seq[1].image)


# --------------------------------------------------------------------------- (d) the TUM sample
def _associate_like_the_benchmark(first: dict, second: dict, max_difference: float) -> list[tuple[float, float]]:
    """The TUM benchmark's associate.py, written out: all pairs closer than max_difference, the
    closest first, each stamp used once."""
    potential = sorted((abs(a - b), a, b) for a in first for b in second if abs(a - b) < max_difference)
    first_keys, second_keys, matches = list(first), list(second), []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def _file_list(path: Path) -> dict[float, str]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, name = line.split()[:2]
            out[float(t)] = name
    return out


def test_tum_sample(tum_dir, tmp_path):
    rgb, depth = _file_list(tum_dir / "rgb.txt"), _file_list(tum_dir / "depth.txt")
    matches = _associate_like_the_benchmark(rgb, depth, 0.02)
    src = open_input(tum_dir, depth=True)
    assert isinstance(src, TumRgbdSequence) and src.layout == "tum"
    assert len(src) == len(matches) == 300
    assert np.array_equal(src.times, [a for a, _ in matches])
    # freiburg1 from the folder name, with its distortion: the frames have the undistorted pinhole K
    assert src.calibration.key == "fr1" and src.calibration.distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    assert src[0].intrinsics == src.intrinsics != src.calibration.intrinsics
    # depth in metres: against the PNG / 5000 (a camera file without distortion leaves the pixels as stored)
    plain = open_input(tum_dir, camera=CameraCalibration(517.3, 516.5, 318.6, 255.3, 640, 480), depth=True)
    for k in (0, 150, 299):
        png = cv2.imread(str(tum_dir / depth[matches[k][1]]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16
        assert np.array_equal(plain.depth(k), png.astype(np.float32) / 5000.0)
        assert np.array_equal(plain[k].depth, plain.depth(k))
        d = src[k].depth  # undistorted with the image: same depths, moved
        assert 0.3 < np.median(d[d > 0]) < 4.0
        assert abs(np.median(d[d > 0]) - np.median(png[png > 0]) / 5000.0) < 0.05
    assert open_input(tum_dir)[0].depth is None and open_input(tum_dir).depth(0) is not None
    # ground truth at the frame times: rotation slerped, position ~linear between the 100 Hz samples
    gt_rows = np.array([[float(v) for v in ln.split()] for ln in (tum_dir / "groundtruth.txt").read_text().splitlines()
                        if ln.strip() and not ln.startswith("#")])
    gt = src.ground_truth
    assert len(gt) == 300 and np.array_equal(gt.meta["frames"], np.arange(300))
    assert np.array_equal(gt.timestamps, src.times)
    slerp = Slerp(gt_rows[:, 0], Rotation.from_quat(gt_rows[:, 4:8]))
    rot_err = (slerp(src.times).inv() * Rotation.from_matrix(gt.poses[:, :3, :3])).magnitude()
    assert rot_err.max() < 1e-6
    lin = np.stack([np.interp(src.times, gt_rows[:, 0], gt_rows[:, 1 + a]) for a in range(3)], -1)
    assert np.abs(gt.poses[:, :3, 3] - lin).max() < 1e-3
    # the raw stream is kept for evaluation by association
    assert len(src.ground_truth_raw) == len(gt_rows)


def test_tum_ground_truth_gaps_and_max_diff(tum_dir, tmp_path):
    """Frames without a motion-capture sample within max_diff get no ground truth."""
    folder = tmp_path / "rgbd_dataset_freiburg1_cut"
    folder.mkdir()
    (folder / "rgb").symlink_to(tum_dir / "rgb")
    (folder / "depth").symlink_to(tum_dir / "depth")
    rgb = (tum_dir / "rgb.txt").read_text().splitlines()
    depth = (tum_dir / "depth.txt").read_text().splitlines()
    (folder / "rgb.txt").write_text("\n".join(rgb[:23]) + "\n")  # 3 comment lines + 20 frames
    (folder / "depth.txt").write_text("\n".join(depth[:23]) + "\n")
    frames = [float(ln.split()[0]) for ln in rgb[3:23]]
    gt_lines = [ln for ln in (tum_dir / "groundtruth.txt").read_text().splitlines() if not ln.startswith("#")]
    # drop every sample from 0.021 s before frame 5 to 0.021 s after frame 9
    gap = (frames[5] - 0.021, frames[9] + 0.021)
    kept = [ln for ln in gt_lines if not gap[0] <= float(ln.split()[0]) <= gap[1]]
    (folder / "groundtruth.txt").write_text("\n".join(kept) + "\n")
    src = open_input(folder)
    assert list(src.ground_truth.meta["frames"]) == [0, 1, 2, 3, 4, *range(10, 20)]
    assert np.array_equal(src.ground_truth.timestamps, src.times[src.ground_truth.meta["frames"]])
    wide = open_input(folder, max_diff=0.2)
    assert len(wide.ground_truth) == 20


# --------------------------------------------------------------------------- (e) undistortion
def _render_board(K, D, size, square=0.05, origin=(-0.225, -0.175), depth=0.5, cells=(9, 7), ss=3):
    """A checkerboard of cells[0] x cells[1] squares on white, on the plane z = depth, seen through
    (K, D): each pixel's ray from cv2.undistortPoints (iterated to convergence), supersampled ss x ss."""
    w, h = size
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    acc = np.zeros((h, w))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for du in off:
        for dv in off:
            pts = np.stack([u + du, v + dv], -1).reshape(-1, 1, 2).astype(np.float64)
            xy = cv2.undistortPoints(pts, K, np.asarray(D, float), criteria=crit).reshape(h, w, 2) * depth
            i = np.floor((xy[..., 0] - origin[0]) / square)
            j = np.floor((xy[..., 1] - origin[1]) / square)
            inside = (i >= 0) & (i < cells[0]) & (j >= 0) & (j < cells[1])
            acc += ~inside | ((i + j) % 2 == 1)
    return (255 * acc / ss ** 2).astype(np.uint8)


def _row_straightness(corners: np.ndarray, cols: int) -> float:
    """Largest distance of a corner from the line fitted through its row (pixels)."""
    worst = 0.0
    for row in corners.reshape(-1, cols, 2):
        c = row - row.mean(0)
        _, _, vt = np.linalg.svd(c)
        worst = max(worst, np.abs(c @ vt[1]).max())
    return worst


def test_undistortion_straightens_a_checkerboard():
    size = (480, 360)
    K = np.array([[300.0, 0, 242.0], [0, 302.0, 178.0], [0, 0, 1]])
    D = (-0.32, 0.12, 0.0008, -0.0006, -0.02)
    board_cols, board_rows = 8, 6  # inner corners of 9 x 7 squares
    origin, square, depth = (-0.27, -0.21), 0.06, 0.5
    img = _render_board(K, D, size, square, origin, depth)
    objp = np.array([[origin[0] + (c + 1) * square, origin[1] + (r + 1) * square, depth]
                     for r in range(board_rows) for c in range(board_cols)])
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)

    def corners(image):
        ok, c = cv2.findChessboardCorners(image, (board_cols, board_rows))
        assert ok
        c = cv2.cornerSubPix(image, c, (5, 5), (-1, -1), crit).reshape(-1, 2)
        if np.linalg.norm(c[0] - c_ref[0]) > np.linalg.norm(c[-1] - c_ref[0]):
            c = c[::-1]  # OpenCV may number the corners from the other end
        return c

    # the distorted render matches cv2.projectPoints with the known coefficients, and is curved
    # (corner detection on this render is good to ~0.3 px: measured 0.27 px at most, 0.10 px mean)
    c_ref = cv2.projectPoints(objp, np.zeros(3), np.zeros(3), K, np.asarray(D))[0].reshape(-1, 2)
    c_dist = corners(img)
    assert np.abs(c_dist - c_ref).max() < 0.4
    bent = _row_straightness(c_dist, board_cols)
    assert bent > 2.0  # measured 2.6 px
    und = Undistorter(CameraCalibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *size, D).intrinsics, D)
    out = und.image(img)
    assert out.shape == img.shape
    c_ref = cv2.projectPoints(objp, np.zeros(3), np.zeros(3), und.intrinsics.K, np.zeros(5))[0].reshape(-1, 2)
    c_und = corners(out)
    straight = _row_straightness(c_und, board_cols)
    assert straight < 0.35 and straight < bent / 7  # measured 0.22 px
    err = np.abs(c_und - c_ref)
    assert err.max() < 0.4 and err.mean() < 0.15  # where the new pinhole K says they are
    # no border outside the lens's view: every output pixel samples inside the stored image
    w, h = size
    assert und.map_x.min() >= -0.5 and und.map_x.max() <= w - 0.5
    assert und.map_y.min() >= -0.5 and und.map_y.max() <= h - 0.5
    # ... and no more is cut than that: the view reaches the stored image's edge somewhere
    assert min(und.map_x.min(), w - 1 - und.map_x.max(), und.map_y.min(), h - 1 - und.map_y.max()) < 1.0
    # zero coefficients: the image passes through untouched
    same = Undistorter(und.source, ())
    assert same.identity and same.image(img) is img and same.intrinsics == und.source


def test_image_folder_is_undistorted_with_the_yaml_coefficients(tmp_path):
    size = (480, 360)
    K = np.array([[300.0, 0, 242.0], [0, 302.0, 178.0], [0, 0, 1]])
    D = (-0.32, 0.12, 0.0008, -0.0006, -0.02)
    folder = tmp_path / "frames"
    folder.mkdir()
    img = _render_board(K, D, size, ss=2)
    for k in range(3):
        cv2.imwrite(str(folder / f"f{k}.png"), img)
    write_camera_yaml(folder / "camera.yaml", CameraCalibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *size, D))
    src = open_input(folder)
    und = Undistorter(src.calibration.intrinsics, D)
    assert src.intrinsics == und.intrinsics
    assert np.array_equal(src[1].gray, und.image(img))


# --------------------------------------------------------------------------- (f) refusals
def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


BAD_CAMERAS = [
    ("fx: 707.0\nfy: 707.0\ncx: 601.0\nwidth: 1226\nheight: 370\n", "missing key 'cy'"),
    ("fx: .nan\nfy: 707.0\ncx: 601.0\ncy: 183.0\nwidth: 1226\nheight: 370\n", "fx = nan is not a finite"),
    ("fx: 0\nfy: 707.0\ncx: 601.0\ncy: 183.0\nwidth: 1226\nheight: 370\n", "focal lengths must be positive"),
    ("fx: 707\nfy: -707.0\ncx: 601.0\ncy: 183.0\nwidth: 1226\nheight: 370\n", "focal lengths must be positive"),
    ("fx: 707\nfy: 707\ncx: 1601.0\ncy: 183.0\nwidth: 1226\nheight: 370\n", "principal point"),
    ("fx: 707\nfy: 707\ncx: 301.0\ncy: 183.0\nwidth: 640\nheight: 480\n", "for 640x480 images but"),
    ("fx: 707\nfy: 707\ncx: 601\ncy: 183\nwidth: 1226\nheight: 370\nk1: .inf\n", "not all finite"),
    ("fx: seven\nfy: 707\ncx: 601\ncy: 183\nwidth: 1226\nheight: 370\n", "'fx' must be a number"),
    ("focal: 707\n", "not a camera calibration"),
    ("fx: [707\n", "not valid YAML"),
]


@pytest.mark.parametrize("text,message", BAD_CAMERAS)
def test_bad_camera_files_are_refused_naming_the_file(kitti_mini, tmp_path, text, message):
    folder = _image_folder(kitti_mini, tmp_path / "frames", n=3)
    _write(folder / "camera.yaml", text)
    with pytest.raises(InputError, match=message) as e:
        open_input(folder)
    assert e.value.path.endswith("camera.yaml")


def test_missing_camera_file(kitti_mini, tmp_path):
    folder = _image_folder(kitti_mini, tmp_path / "frames", n=3)
    with pytest.raises(InputError, match="not found") as e:
        open_input(folder, camera=tmp_path / "nope.yaml")
    assert e.value.path.endswith("nope.yaml")
    (folder / "camera.yaml").unlink()
    with pytest.raises(InputError, match="no camera calibration"):
        open_input(folder)


@pytest.mark.parametrize("fx,message", [("nan", "not a finite"), ("0", "must be positive"),
                                        ("-707.0912", "must be positive"), ("inf", "not a finite")])
def test_kitti_calib_with_bad_focal_length(kitti_mini, tmp_path, fx, message):
    seq = tmp_path / "kitti" / "sequences" / "s"
    (seq / "image_0").mkdir(parents=True)
    for p in sorted((kitti_mini / "sequences" / "seq1" / "image_0").glob("*.png"))[:3]:
        _link(p, seq / "image_0" / p.name)
    lines = (kitti_mini / "sequences" / "seq1" / "calib.txt").read_text().splitlines()
    vals = lines[0].split()
    vals[1] = fx
    lines[0] = " ".join(vals)
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    for open_it in (lambda: KittiOdometrySequence(tmp_path / "kitti", "s"), lambda: open_input(seq)):
        with pytest.raises(InputError, match=message) as e:
            open_it()
        assert "calib.txt:1" in str(e.value) and "P0" in str(e.value)


def test_mixed_sizes_and_unsorted_times_are_refused(kitti_mini, tmp_path):
    folder = _image_folder(kitti_mini, tmp_path / "frames", n=4)
    _write(folder / "times.txt", "0.0\n0.1\n0.3\n0.2\n")
    with pytest.raises(InputError, match=r"times\.txt:4.*not strictly increasing"):
        open_input(folder)
    _write(folder / "times.txt", "0.0\n0.1\n0.1\n0.2\n")
    with pytest.raises(InputError, match=r"times\.txt:3"):
        open_input(folder)
    _write(folder / "times.txt", "0.0\n0.1\n0.2\n")
    with pytest.raises(InputError, match="3 timestamps but 4 images"):
        open_input(folder)
    (folder / "times.txt").unlink()
    small = cv2.resize(cv2.imread(str(folder / "000002.png")), (613, 185))
    (folder / "000002.png").unlink()
    cv2.imwrite(str(folder / "000002.png"), small)
    with pytest.raises(InputError, match="mixed image sizes.*613x185") as e:
        open_input(folder)
    assert e.value.path.endswith("000002.png")
    # the same in the KITTI layout, which accepted both before
    seq = tmp_path / "kitti" / "sequences" / "s"
    (seq / "image_0").mkdir(parents=True)
    for p in sorted(folder.glob("*.png")):
        _link(p, seq / "image_0" / p.name)
    shutil.copy(kitti_mini / "sequences" / "seq1" / "calib.txt", seq)
    with pytest.raises(InputError, match="mixed image sizes") as e:
        KittiOdometrySequence(tmp_path / "kitti", "s")
    assert e.value.path.endswith("000002.png")
    (seq / "image_0" / "000002.png").unlink()
    _link(kitti_mini / "sequences" / "seq1" / "image_0" / "000002.png", seq / "image_0" / "000002.png")
    _write(seq / "times.txt", "# stamps\n0.0\n0.2\n0.1\n0.3\n")
    with pytest.raises(InputError, match=r"times\.txt:4.*not strictly increasing"):
        KittiOdometrySequence(tmp_path / "kitti", "s")
    # an unreadable frame header: open_input refuses at once
    (seq / "times.txt").unlink()
    (seq / "image_0" / "000003.png").unlink()
    (seq / "image_0" / "000003.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="unreadable image") as e:
        open_input(seq)
    assert e.value.path.endswith("000003.png")


def _tum_copy(tum_dir: Path, folder: Path, n: int = 8) -> Path:
    folder.mkdir()
    for sub in ("rgb", "depth"):
        (folder / sub).mkdir()
    for name in ("rgb.txt", "depth.txt"):
        lines = (tum_dir / name).read_text().splitlines()
        (folder / name).write_text("\n".join(lines[: 3 + n]) + "\n")
        for ln in lines[3: 3 + n]:
            f = ln.split()[1]
            _link(tum_dir / f, folder / f)
    shutil.copy(tum_dir / "groundtruth.txt", folder)
    return folder


def test_tum_layout_problems_are_refused(tum_dir, tmp_path):
    folder = _tum_copy(tum_dir, tmp_path / "rgbd_dataset_freiburg1_rpy")
    assert len(open_input(folder)) == 8
    lines = (folder / "rgb.txt").read_text().splitlines()
    swapped = lines.copy()
    swapped[5], swapped[6] = swapped[6], swapped[5]
    _write(folder / "rgb.txt", "\n".join(swapped) + "\n")
    with pytest.raises(InputError, match=r"rgb\.txt:7.*not strictly increasing"):
        open_input(folder)
    _write(folder / "rgb.txt", "\n".join(lines) + "\n")
    # a mix-up: rgb.txt without the rgb/ folder it lists
    shutil.rmtree(folder / "rgb")
    with pytest.raises(InputError, match=r"rgb\.txt:4.*no rgb/ folder"):
        open_input(folder)
    # a frame listed but missing
    folder = _tum_copy(tum_dir, tmp_path / "rgbd_dataset_freiburg1_b")
    victim = lines[7].split()[1]
    (folder / victim).unlink()
    with pytest.raises(InputError, match=r"rgb\.txt:8.*missing"):
        open_input(folder)
    # no camera: a folder name that names no Kinect and no camera.yaml
    folder = _tum_copy(tum_dir, tmp_path / "my_kinect")
    with pytest.raises(InputError, match="no camera calibration"):
        open_input(folder)
    write_camera_yaml(folder / "camera.yaml", CameraCalibration(535.4, 539.2, 320.1, 247.6, 640, 480))
    assert open_input(folder).intrinsics.fx == 535.4
    # depth of another size than the rgb images
    d0 = folder / (folder / "depth.txt").read_text().splitlines()[4].split()[1]
    small = cv2.resize(cv2.imread(str(d0), cv2.IMREAD_UNCHANGED), (320, 240), interpolation=cv2.INTER_NEAREST)
    d0.unlink()
    cv2.imwrite(str(d0), small)
    with pytest.raises(InputError, match="mixed depth image sizes"):
        open_input(folder)


def test_layout_mixups_and_unknown_inputs(kitti_mini, tum_dir, tmp_path):
    folder = _tum_copy(tum_dir, tmp_path / "rgbd_dataset_freiburg1_x", n=3)
    shutil.copy(kitti_mini / "sequences" / "seq1" / "calib.txt", folder)
    with pytest.raises(InputError, match=r"several layouts.*calib\.txt.*rgb\.txt") as e:
        open_input(folder)
    assert e.value.path == str(folder)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="looked for.*KITTI odometry.*TUM RGB-D.*EuRoC.*ROS.*video.*images"):
        open_input(empty)
    with pytest.raises(InputError, match="input not found"):
        open_input(tmp_path / "nothing")
    note = _write(tmp_path / "notes.txt", "hello")
    with pytest.raises(InputError, match="looked for"):
        open_input(note)
    with pytest.raises(InputError, match="single image"):
        open_input(kitti_mini / "sequences" / "seq1" / "image_0" / "000000.png")
    with pytest.raises(InputError, match="KITTI odometry image folder"):
        open_input(kitti_mini / "sequences" / "seq1" / "image_0")
    calibless = tmp_path / "k" / "sequences" / "s"
    (calibless / "image_0").mkdir(parents=True)
    with pytest.raises(InputError, match="no calib.txt"):
        open_input(calibless)
    with pytest.raises(InputError, match="--topic applies to ROS bags only"):
        open_input(kitti_mini / "sequences" / "seq1", topic="/cam")
    with pytest.raises(InputError, match="no sensor depth"):
        open_input(kitti_mini / "sequences" / "seq1", depth=True)


# --------------------------------------------------------------------------- camera YAML formats
def test_camera_yaml_formats(tmp_path):
    lvo = read_camera_yaml(_write(tmp_path / "lvo.yaml", "fx: 500\nfy: 501\ncx: 320\ncy: 240\nwidth: 640\n"
                                  "height: 480\nk1: -0.1\nk2: 0.01\np1: 0.001\np2: -0.002\nk3: 0.0005\nfps: 30\n"))
    assert (lvo.fx, lvo.fy, lvo.cx, lvo.cy, lvo.width, lvo.height, lvo.fps) == (500, 501, 320, 240, 640, 480, 30)
    assert lvo.distortion == (-0.1, 0.01, 0.001, -0.002, 0.0005) and lvo.model == "pinhole"
    plain = read_camera_yaml(_write(tmp_path / "plain.yaml", "fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\n"
                                    "height: 480\n"))
    assert plain.distortion == () and not plain.distorted
    fish = read_camera_yaml(_write(tmp_path / "fish.yaml", "model: fisheye\nfx: 300\nfy: 300\ncx: 320\ncy: 240\n"
                                   "width: 640\nheight: 480\nk1: 0.1\nk2: -0.01\nk3: 0.002\nk4: -0.0003\n"))
    assert fish.model == "fisheye" and fish.distortion == (0.1, -0.01, 0.002, -0.0003)
    ros = read_camera_yaml(_write(tmp_path / "ros.yaml", """image_width: 752
image_height: 480
camera_name: cam0
camera_matrix:
  rows: 3
  cols: 3
  data: [458.654, 0, 367.215, 0, 457.296, 248.375, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [458.654, 0, 367.215, 0, 0, 457.296, 248.375, 0, 0, 0, 1, 0]
"""))
    assert (ros.fx, ros.fy, ros.cx, ros.cy, ros.width, ros.height) == (458.654, 457.296, 367.215, 248.375, 752, 480)
    assert ros.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0)
    orb2 = read_camera_yaml(_write(tmp_path / "TUM1.yaml", """%YAML:1.0

# Camera calibration and distortion parameters (OpenCV)
Camera.fx: 517.306408
Camera.fy: 516.469215
Camera.cx: 318.643040
Camera.cy: 255.313989

Camera.k1: 0.262383
Camera.k2: -0.953104
Camera.p1: -0.005358
Camera.p2: 0.002628
Camera.k3: 1.163314

Camera.fps: 30.0
Camera.RGB: 1
ORBextractor.nFeatures: 1000
Viewer:
  KeyFrameSize: 0.05
  Points: [1, 2]
"""))
    assert (orb2.fx, orb2.cy, orb2.fps) == (517.306408, 255.313989, 30.0)
    assert orb2.distortion == (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)
    assert not orb2.has_size  # ORB-SLAM2 files carry none: taken from the images
    assert orb2.with_size(640, 480, "x.png").width == 640
    orb3 = read_camera_yaml(_write(tmp_path / "EuRoC.yaml", """%YAML:1.0
File.version: "1.0"
Camera.type: "PinHole"
Camera1.fx: 458.654
Camera1.fy: 457.296
Camera1.cx: 367.215
Camera1.cy: 248.375
Camera1.k1: -0.28340811
Camera1.k2: 0.07395907
Camera1.p1: 0.00019359
Camera1.p2: 1.76187114e-05
Camera.width: 752
Camera.height: 480
Camera.fps: 20
Stereo.T_c1_c2: !!opencv-matrix
  rows: 4
  cols: 4
  dt: f
  data: [1, 0, 0, 0.11, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
"""))
    assert (orb3.fx, orb3.width, orb3.height) == (458.654, 752, 480)
    assert orb3.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    kb = read_camera_yaml(_write(tmp_path / "kb.yaml", """%YAML:1.0
File.version: "1.0"
Camera.type: "KannalaBrandt8"
Camera1.fx: 190.97847715128717
Camera1.fy: 190.9733070521226
Camera1.cx: 254.93170605935475
Camera1.cy: 256.8974428996504
Camera1.k1: 0.0034823894022493434
Camera1.k2: 0.0007150348452162257
Camera1.k3: -0.0020532361418706202
Camera1.k4: 0.00020293673591811182
Camera.width: 512
Camera.height: 512
"""))
    assert kb.model == "fisheye" and len(kb.distortion) == 4
    assert Undistorter(kb.intrinsics, kb.distortion, kb.model).intrinsics.width == 512
    euroc = read_camera_yaml(_write(tmp_path / "sensor.yaml", """sensor_type: camera
T_BS:
  cols: 4
  rows: 4
  data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375]
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""))
    assert (euroc.fx, euroc.width, euroc.fps) == (458.654, 752, 20)
    # the formats' own mistakes, with the key named
    with pytest.raises(InputError, match="Camera.fy") as e:
        read_camera_yaml(_write(tmp_path / "orb_bad.yaml", "%YAML:1.0\nCamera.fx: 500\nCamera.cx: 320\n"
                                "Camera.cy: 240\n"))
    assert e.value.path.endswith("orb_bad.yaml")
    with pytest.raises(InputError, match="camera_matrix.*has 6 numbers"):
        read_camera_yaml(_write(tmp_path / "ros_bad.yaml", "image_width: 640\nimage_height: 480\n"
                                "camera_matrix: {rows: 2, cols: 3, data: [1, 0, 0, 0, 1, 0]}\n"))
    with pytest.raises(InputError, match="unsupported distortion model"):
        read_camera_yaml(_write(tmp_path / "model_bad.yaml", "fx: 1\nfy: 1\ncx: 1\ncy: 1\nwidth: 4\nheight: 4\n"
                                "model: polynomial\n"))
    with pytest.raises(InputError, match="not a readable OpenCV YAML") as e:
        read_camera_yaml(_write(tmp_path / "orb_broken.yaml", "%YAML:1.0\nCamera.fx: [1, 2\nCamera.fy 3\n"))
    assert e.value.path.endswith("orb_broken.yaml")
    with pytest.raises(InputError, match="Camera.fx.*positive"):
        read_camera_yaml(_write(tmp_path / "orb_zero.yaml", "%YAML:1.0\nCamera.fx: 0.0\nCamera.fy: 500\n"
                                "Camera.cx: 320\nCamera.cy: 240\n"))


def test_camera_yaml_round_trip(tmp_path):
    c = CameraCalibration(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633), fps=30.0)
    write_camera_yaml(tmp_path / "c.yaml", c)
    back = read_camera_yaml(tmp_path / "c.yaml")
    assert (back.fx, back.fy, back.cx, back.cy, back.width, back.height, back.distortion, back.fps) == \
        (c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.distortion, c.fps)


def test_selection_interface_and_protocol(tum_dir):
    src = open_input(tum_dir, stride=10, start=5, end=100, depth=True)
    assert isinstance(src, FrameSelection) and isinstance(src, src_mod.DepthSource)
    assert len(src) == len(range(5, 100, 10)) and src.layout == "tum"
    full = open_input(tum_dir)
    assert np.array_equal(src.times, full.times[5:100:10])
    assert np.array_equal(src.depth(3), full.depth(35)) and np.array_equal(src[3].depth, full.depth(35))
    # TUM ground truth stays in the motion-capture world (not re-based)
    assert np.allclose(src.ground_truth.poses, full.ground_truth.poses[5:100:10])


def test_raw_image_encodings():
    """sensor_msgs/Image decoding against images built by hand: padded rows, 16-bit big-endian,
    and a Bayer RGGB mosaic of a flat colour (ROS names the first row's pattern)."""
    from types import SimpleNamespace

    from lvo.data.rosbag import decode_raw_image

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    padded = np.zeros((6, 5 * 3 + 7), np.uint8)  # step 22 > 15
    padded[:, :15] = rgb.reshape(6, 15)
    msg = SimpleNamespace(encoding="rgb8", height=6, width=5, step=22, is_bigendian=0, data=padded.ravel())
    assert np.array_equal(decode_raw_image(msg, "m"), rgb)
    msg = SimpleNamespace(encoding="bgr8", height=6, width=5, step=15, is_bigendian=0,
                          data=rgb[..., ::-1].copy().ravel())
    assert np.array_equal(decode_raw_image(msg, "m"), rgb)
    deep = (rng.integers(0, 256, (4, 3)) * 257).astype(">u2")
    msg = SimpleNamespace(encoding="mono16", height=4, width=3, step=6, is_bigendian=1,
                          data=np.frombuffer(deep.tobytes(), np.uint8))
    assert np.array_equal(decode_raw_image(msg, "m"), (deep.astype(np.uint16) // 257).astype(np.uint8))
    colour = np.array([200, 30, 60], np.uint8)
    mosaic = np.zeros((8, 8), np.uint8)
    mosaic[0::2, 0::2] = colour[0]
    mosaic[0::2, 1::2] = colour[1]
    mosaic[1::2, 0::2] = colour[1]
    mosaic[1::2, 1::2] = colour[2]
    msg = SimpleNamespace(encoding="bayer_rggb8", height=8, width=8, step=8, is_bigendian=0, data=mosaic.ravel())
    out = decode_raw_image(msg, "m")
    assert out.shape == (8, 8, 3) and np.array_equal(out[3, 3], colour)
    with pytest.raises(InputError, match="unsupported image encoding '32FC1'") as e:
        decode_raw_image(SimpleNamespace(encoding="32FC1", height=1, width=1, step=4, is_bigendian=0,
                                         data=np.zeros(4, np.uint8)), "bag [topic] message 3")
    assert e.value.path == "bag [topic] message 3"
    with pytest.raises(InputError, match="does not hold"):
        decode_raw_image(SimpleNamespace(encoding="mono8", height=4, width=4, step=4, is_bigendian=0,
                                         data=np.zeros(10, np.uint8)), "m")


def test_training_windows_from_any_input(kitti_mini, tum_dir, tmp_path):
    """lvo.data.windows reads windows through any input: a video as the KITTI frames (within
    compression), TUM undistorted with its pinhole intrinsics."""
    from lvo.data.windows import WindowDataset, input_sources, odometry_sources

    video = _video(kitti_mini, tmp_path / "seq1.mp4")
    (vid,) = input_sources([video], (0.0, 0.5))
    (ref,) = odometry_sources(kitti_mini, ["seq1"], None, (0.0, 0.5))
    assert len(vid) == len(ref) == 25 and vid.intrinsics == ref.intrinsics
    a = WindowDataset([vid], 3, 64, 208, augment=False)
    b = WindowDataset([ref], 3, 64, 208, augment=False)
    assert len(a) == len(b) == 23
    assert np.allclose(a[4]["K"].numpy(), b[4]["K"].numpy())
    assert (a[4]["images"] - b[4]["images"]).abs().mean() < 4 / 255
    (tum,) = input_sources([tum_dir], (0.0, 0.05))
    seq = open_input(tum_dir)
    assert len(tum) == 15 and tum.intrinsics == seq.intrinsics
    ds = WindowDataset([tum], 3, 48, 64, augment=False, cache=True)
    expect = cv2.resize(np.rint(seq[2].image * 255).astype(np.uint8), (64, 48), interpolation=cv2.INTER_AREA)
    assert np.array_equal(ds.frame(0, 2), expect)
