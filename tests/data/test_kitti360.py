"""SSCBench-KITTI-360: a hand-made miniature dataset in the documented format, the devkit camera model, malformed
files, and the synthetic writer read back."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from PIL import Image

from vg3s.data.configs import SyntheticConfig
from vg3s.data.kitti360 import (
    KITTI360_PC_RANGE,
    KITTI360_SHAPE,
    KITTI360_VOXEL_SIZE,
    load_kitti360_calib,
    load_preprocessed_labels,
    read_poses,
    read_sscbench_voxels,
    split_sequences,
    sscbench_frames,
    unpack_bits,
    write_kitti360_synthetic,
)
from vg3s.errors import DataError

SEQ = "2013_05_28_drive_0006_sync"  # SSCBench's validation sequence
N = 256 * 256 * 32
P_RECT = np.array([[552.5, 0.0, 682.0, 0.0], [0.0, 552.5, 238.8, 0.0], [0.0, 0.0, 1.0, 0.0]])
A = 0.01  # rectification: a small rotation about the camera's x axis
R_RECT = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(A), -math.sin(A)], [0.0, math.sin(A), math.cos(A)]])
# camera 0 (x right, y down, z forward) in the Velodyne frame (x forward, y left, z up)
R_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_CV = np.array([0.8, 0.3, -0.18])

# (voxel index, raw SemanticKITTI-style id, expected training label)
VOXELS = [((10, 128, 5), 10, 1), ((20, 100, 3), 40, 7), ((20, 101, 3), 60, 7), ((30, 50, 10), 71, 255),
          ((31, 50, 10), 252, 1), ((40, 60, 2), 44, 8), ((41, 60, 2), 300, 255)]


def _flat(i, j, k) -> int:  # C order [x][y][z]
    return (i * 256 + j) * 32 + k


def _row(m) -> str:
    return " ".join(f"{x:.9e}" for x in np.asarray(m).ravel())


@pytest.fixture()
def mini_kitti(tmp_path):
    """Two samples of sequence 06 written byte by byte from the format (not with vg3s's writer)."""
    cal = tmp_path / "calibration"
    cal.mkdir()
    (cal / "perspective.txt").write_text(  # KITTI-360's own files start with a text line
        "calib_time: 09-Jan-2012 13:57:47\nimage_00: 1408 376\nS_00: 1.392000e+03 5.120000e+02\n"
        f"P_rect_00: {_row(P_RECT)}\nR_rect_00: {_row(R_RECT)}\nS_rect_00: 1.408000e+03 3.760000e+02\n"
        f"P_rect_01: {_row(P_RECT)}\nR_rect_01: {_row(np.eye(3))}\n")
    (cal / "calib_cam_to_velo.txt").write_text(_row(np.c_[R_CV, T_CV]) + "\n")
    (cal / "calib_cam_to_pose.txt").write_text(
        f"image_00: {_row(np.c_[np.eye(3), [1.5, 0.0, 1.7]])}\nimage_01: {_row(np.c_[np.eye(3), [1.5, -0.6, 1.7]])}\n")
    seq = tmp_path / "data_2d_raw" / SEQ
    (seq / "voxels").mkdir(parents=True)
    (seq / "image_00" / "data_rect").mkdir(parents=True)
    raw = np.zeros(N, dtype="<u2")
    for idx, rid, _ in VOXELS:
        raw[_flat(*idx)] = rid
    raw.tofile(seq / "voxels" / "000000.label")
    invalid = np.zeros(N, dtype=np.uint8)  # SSCBench-KITTI-360: one byte per voxel
    invalid[_flat(0, 0, 0)] = invalid[_flat(20, 100, 3)] = 1  # an empty and a labelled voxel
    invalid.tofile(seq / "voxels" / "000000.invalid")
    raw[_flat(10, 128, 5)] = 0
    raw.tofile(seq / "voxels" / "000005.label")
    packed = np.zeros(N // 8, dtype=np.uint8)  # SemanticKITTI's bit packing, most significant bit first
    for i in (_flat(1, 2, 3), _flat(255, 255, 31)):
        packed[i // 8] |= 1 << (7 - i % 8)
    packed.tofile(seq / "voxels" / "000005.invalid")
    Image.new("RGB", (1408, 376)).save(seq / "image_00" / "data_rect" / "000000.png")
    Image.new("RGB", (1408, 376)).save(seq / "image_00" / "data_rect" / "0000000005.png")  # raw KITTI-360 name
    (seq / "pose.txt").write_text(f"0 {_row(np.c_[np.eye(3), [1, 2, 3]])}\n5 {_row(np.c_[np.eye(3), [4, 2, 3]])}\n")
    return tmp_path


def test_labels_read_back_voxel_by_voxel(mini_kitti):
    frames = sscbench_frames(mini_kitti, split_sequences(mini_kitti, "val"))
    assert [(f.sequence, f.frame) for f in frames] == [(SEQ, 0), (SEQ, 5)]
    assert frames[0].image_file.name == "000000.png" and frames[1].image_file.name == "0000000005.png"
    np.testing.assert_allclose(frames[1].pose[:3, 3], [4, 2, 3])
    lab0, lab5 = frames[0].load_labels(), frames[1].load_labels()
    assert lab0.shape == KITTI360_SHAPE and lab0.dtype == np.uint8
    expect = np.zeros(KITTI360_SHAPE, dtype=np.uint8)
    for idx, _, label in VOXELS:
        expect[idx] = label
    e0 = expect.copy()
    e0[0, 0, 0] = 255  # invalid and empty -> ignored; the invalid but labelled road voxel keeps its label
    np.testing.assert_array_equal(lab0, e0)
    e5 = expect.copy()
    e5[10, 128, 5] = 0
    e5[1, 2, 3] = e5[255, 255, 31] = 255
    np.testing.assert_array_equal(lab5, e5)
    # the preprocessed layout (MonoScene's *_1_1.npy) reads to the same labels
    pre = mini_kitti / "preprocess" / "labels" / SEQ
    pre.mkdir(parents=True)
    np.save(pre / "000010_1_1.npy", e5.astype(np.float32))
    np.save(pre / "000020_1_1.npy", e5.astype(np.float32))  # after a missing sample (15): a new run
    frames = sscbench_frames(mini_kitti, [SEQ])
    assert [(f.frame, f.segment) for f in frames] == [(0, 0), (5, 0), (10, 0), (20, 1)]
    np.testing.assert_array_equal(frames[2].load_labels(), e5)


def _monoscene_pixels(velo2cam: np.ndarray, cam_k: np.ndarray, p: np.ndarray) -> np.ndarray:
    """MonoScene ``helpers.py`` ``vox2pix`` for one point: ``K @ (T_velo_2_cam @ p)``, divided by depth."""
    c = velo2cam[:3, :3] @ p + velo2cam[:3, 3]
    return (cam_k @ c)[:2] / c[2]


def test_camera_model_matches_a_hand_projection(mini_kitti):
    calib = load_kitti360_calib(mini_kitti, apply_r_rect=True)
    assert calib.image_size == (376, 1408)
    p = np.array([10.0, 2.0, 0.5])  # a point in the Velodyne (label) frame
    p_rect = R_RECT @ (R_CV.T @ (p - T_CV))  # the devkit: R_rect_00 @ inv(cam_to_velo)
    u, v = 552.5 * p_rect[0] / p_rect[2] + 682.0, 552.5 * p_rect[1] / p_rect[2] + 238.8
    h = sscbench_frames(mini_kitti, [SEQ], calib)[0].lidar2img[0] @ np.append(p, 1.0)
    assert h[2] == pytest.approx(p_rect[2]) and (h[0] / h[2], h[1] / h[2]) == (pytest.approx(u), pytest.approx(v))
    assert (round(h[0] / h[2]), round(h[1] / h[2])) == (round(u), round(v))  # the devkit's integer pixel
    assert 0 <= u < 1408 and 0 <= v < 376
    # the default is the benchmark's: MonoScene projects with P @ inv(cam2velo), no R_rect_00; the switch moves
    # this point by the 0.57 degree rotation about x: 552.5 px * tan(0.01) ~ 5.5 px, vertically
    bench = load_kitti360_calib(mini_kitti)
    assert not bench.apply_r_rect and "without R_rect_00" in bench.source and "calibration" in bench.source
    hb = sscbench_frames(mini_kitti, [SEQ], bench)[0].lidar2img[0] @ np.append(p, 1.0)
    want = _monoscene_pixels(np.linalg.inv(np.r_[np.c_[R_CV, T_CV], [[0, 0, 0, 1]]]), P_RECT[:, :3], p)
    np.testing.assert_allclose(hb[:2] / hb[2], want, atol=1e-9)
    shift = hb[:2] / hb[2] - (u, v)
    assert abs(shift[0]) < 0.5 and 4.5 < abs(shift[1]) < 6.5
    np.testing.assert_allclose(calib.cam_to_pose[:3, 3], [1.5, 0.0, 1.7])
    # Velodyne -> world of frame 5 (pose: a shift by (4, 2, 3)): camera = R_CV^T (p - T_CV), pose = camera + (1.5, 0,
    # 1.7), world = pose + (4, 2, 3)
    v2w = sscbench_frames(mini_kitti, [SEQ], calib)[1].velo2world
    np.testing.assert_allclose(v2w[:3, :3] @ p + v2w[:3, 3], R_CV.T @ (p - T_CV) + [5.5, 2.0, 4.7], atol=1e-9)


def test_sscbench_readme_layout_without_calibration(mini_kitti, caplog):
    """SSCBench's README layout has no calibration/: the benchmark's own calibration (MonoScene
    kitti_360_dataset.py:247-301) is used, and the log says so."""
    import logging
    import shutil

    from vg3s.data.builder import build_kitti360
    from vg3s.data.datasets import Kitti360DataConfig
    from vg3s.data.kitti360 import SSCBENCH_CAM_TO_VELO, SSCBENCH_P

    shutil.rmtree(mini_kitti / "calibration")
    calib = load_kitti360_calib(mini_kitti)
    assert "SSCBench's built-in calibration" in calib.source and calib.image_size == (376, 1408)
    p = np.array([12.0, -3.0, 0.2])
    v2c = np.linalg.inv(np.r_[np.asarray(SSCBENCH_CAM_TO_VELO), [[0, 0, 0, 1]]])
    h = sscbench_frames(mini_kitti, [SEQ])[0].lidar2img[0] @ np.append(p, 1.0)
    np.testing.assert_allclose(h[:2] / h[2], _monoscene_pixels(v2c, np.asarray(SSCBENCH_P)[:, :3], p), atol=1e-9)
    with pytest.raises(DataError, match="apply_r_rect=true needs R_rect_00.*no calibration/"):
        load_kitti360_calib(mini_kitti, apply_r_rect=True)
    cfg = Kitti360DataConfig(root=str(mini_kitti), train_split="val", val_split="val", num_workers=0)
    with caplog.at_level(logging.INFO, logger="vg3s.data.kitti360"):
        _, val = build_kitti360(cfg, (376, 1408))
    assert len(val) == 2 and "KITTI-360 calibration: SSCBench's built-in calibration" in caplog.text
    with pytest.raises(DataError, match="data.num_frames=2 needs"):
        build_kitti360(dataclasses.replace(cfg, num_frames=2), (376, 1408))


@pytest.mark.parametrize("name, content, match", [
    ("000000.label", np.zeros(100, "<u2"), "truncated or not an SSCBench .label"),
    ("000000.invalid", np.zeros(1000, np.uint8), r"expected 2097152 \(one per voxel"),
    ("000000.invalid", np.full(N, 2, np.uint8), "must hold 0 / 1 values"),
    ("000000.label", np.full(N, 400, "<u2"), "raw id 400, outside SSCBench's learning map"),
])
def test_malformed_voxel_files(mini_kitti, name, content, match):
    content.tofile(mini_kitti / "data_2d_raw" / SEQ / "voxels" / name)
    with pytest.raises(DataError, match=match) as e:
        sscbench_frames(mini_kitti, [SEQ])[0].load_labels()
    assert name in str(e.value) and SEQ in str(e.value)


def test_malformed_calibration_poses_and_layout(mini_kitti, tmp_path_factory):
    calib = load_kitti360_calib(mini_kitti)
    cal = mini_kitti / "calibration"
    good = (cal / "perspective.txt").read_text()
    (cal / "perspective.txt").write_text(good.replace("R_rect_00", "R_rect_0x"))
    with pytest.raises(DataError, match="perspective.txt has no 'R_rect_00'"):
        load_kitti360_calib(mini_kitti)
    (cal / "perspective.txt").write_text(good.replace("P_rect_00: ", "P_rect_00: 1 "))
    with pytest.raises(DataError, match="'P_rect_00' has 13 values, expected 12"):
        load_kitti360_calib(mini_kitti)
    (cal / "perspective.txt").write_text(good.replace("R_rect_00: ", "R_rect_00: x "))
    with pytest.raises(DataError, match="perspective.txt: 'R_rect_00' is not numeric"):
        load_kitti360_calib(mini_kitti)
    (cal / "perspective.txt").write_text(good)
    (cal / "calib_cam_to_velo.txt").write_text("1 2 3\n")
    with pytest.raises(DataError, match="calib_cam_to_velo.txt holds 3 numbers, expected 12"):
        load_kitti360_calib(mini_kitti)
    (cal / "calib_cam_to_velo.txt").unlink()
    with pytest.raises(DataError, match="download KITTI-360's calibration"):
        load_kitti360_calib(mini_kitti)
    bad = tmp_path_factory.mktemp("poses") / "poses.txt"
    bad.write_text("0 1 2 3\n")
    with pytest.raises(DataError, match="line 1 has 4 numbers"):
        read_poses(bad)
    npy = bad.parent / "x_1_1.npy"
    np.save(npy, np.full(KITTI360_SHAPE, 20, np.float32))
    with pytest.raises(DataError, match="labels 0..18 or 255"):
        load_preprocessed_labels(npy)
    with pytest.raises(DataError, match="has no samples"):
        sscbench_frames(mini_kitti, ["2013_05_28_drive_0009_sync"], calib)
    with pytest.raises(DataError, match="unknown SSCBench split"):
        split_sequences(mini_kitti, "bogus")
    with pytest.raises(DataError, match="do not exist"):
        read_sscbench_voxels(mini_kitti / "none.label", None)


#: the synthetic writer's settings of the tests below: two train scenes (2 and 1 key frames), one val scene
SYNTH = SyntheticConfig(num_train=3, num_val=1, frames_per_scene=2, seed=4, native_size=[24, 88])


@pytest.fixture(scope="module")
def synthetic_kitti(tmp_path_factory):
    return write_kitti360_synthetic(tmp_path_factory.mktemp("k360"), SYNTH, show_progress=False)


@pytest.mark.slow
def test_synthetic_writer_round_trip(synthetic_kitti):
    from vg3s.data.export import frame_labels_in, generation_range, split_scenes, synthetic_lidar2ego
    from vg3s.data.formats.kitti360.writer import _FROM_SYNTHETIC

    root, synth = synthetic_kitti, SYNTH
    seqs = split_sequences(root, "train")[:1]
    frames = sscbench_frames(root, seqs, load_kitti360_calib(root, apply_r_rect=True))  # the rendering's truth
    assert seqs == ["2013_05_28_drive_0000_sync"] and [f.frame for f in frames] == [0, 5]
    # the labels read back are the world's (mapped to SSCBench classes), ignored where invalid and empty
    velo2ego = np.eye(4)
    velo2ego[:3, 3] = synthetic_lidar2ego()[:3, 3]
    gen = generation_range(KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE, velo2ego)
    _, scene = next(split_scenes(synth, "train", gen, KITTI360_VOXEL_SIZE, (24, 88)))
    # the second key frame: its grid is a shifted slice of the scene's
    want = _FROM_SYNTHETIC[frame_labels_in(scene, 1, velo2ego, KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE)]
    invalid = np.fromfile(frames[1].invalid_file, dtype=np.uint8).reshape(KITTI360_SHAPE).astype(bool)
    want[invalid & (want == 0)] = 255
    np.testing.assert_array_equal(frames[1].load_labels(), want)
    assert 0.05 < invalid.mean() < 0.95 and {1, 7, 13} <= set(np.unique(want))
    # voxels the LiDAR sees are valid: the ground right in front of it is never invalid
    assert not invalid[5:25, 120:136, 0:2].all()
    # the files agree with each other as KITTI-360's do: cam0_to_world = pose @ cam_to_pose @ inv(R_rect), and a
    # Velodyne point projects to the same pixel through the label frame and through the world
    calib = load_kitti360_calib(root)
    cam_poses = read_poses(root / "data_2d_raw" / seqs[0] / "cam0_to_world.txt")
    r4 = np.eye(4)
    r4[:3, :3] = calib.R_rect
    for f in frames:
        np.testing.assert_allclose(cam_poses[f.frame], f.pose @ calib.cam_to_pose @ np.linalg.inv(r4), atol=1e-6)
        # the synthetic Velodyne sits at the LiDAR: 0.986 m ahead of the ego origin, 1.84 m up, KITTI axes
        ego2world = f.pose
        np.testing.assert_allclose(f.velo2world, ego2world @ velo2ego, atol=1e-6)
        p = np.array([8.0, -1.0, -1.7, 1.0])  # the road, 8 m ahead
        world = f.pose @ calib.cam_to_pose @ np.linalg.inv(calib.cam_to_velo) @ p
        rect = np.linalg.inv(cam_poses[f.frame]) @ world
        h = f.lidar2img[0] @ p
        assert (h[0] / h[2], h[1] / h[2]) == (pytest.approx(calib.K[0, 0] * rect[0] / rect[2] + calib.K[0, 2]),
                                              pytest.approx(calib.K[1, 1] * rect[1] / rect[2] + calib.K[1, 2]))
        assert 0 <= h[0] / h[2] < 88 and 12 <= h[1] / h[2] < 24  # on the lower half of the image
        assert Image.open(f.image_file).size == (88, 24)


# --------------------------------------------------------------------------- the official readers, re-implemented
def _devkit_read_variable(text: str, name: str, m: int, n: int) -> np.ndarray | None:
    """kitti360scripts ``devkits/commons/loadCalibration.py:9-33`` ``readVariable``: the first line starting with
    ``name``, its numbers after ``name:``; other lines are never parsed."""
    line = next((ln for ln in text.splitlines(keepends=True) if ln.startswith(name)), None)
    if line is None:
        return None
    values = line.replace(f"{name}:", "").split()
    assert len(values) == m * n
    return np.array([float(x) for x in values]).reshape(m, n)


def _devkit_calibration(cal) -> dict[str, np.ndarray]:
    """``loadPerspectiveIntrinsic`` (:62-82), ``loadCalibrationCameraToPose`` (:35-51), ``loadCalibrationRigid``
    (:54-59) of a calibration/ folder."""
    last = np.array([[0, 0, 0, 1.0]])
    persp, pose = (cal / "perspective.txt").read_text(), (cal / "calib_cam_to_pose.txt").read_text()
    out = {k: np.concatenate([_devkit_read_variable(persp, k, 3, 4), last]) for k in ("P_rect_00", "P_rect_01")}
    out.update({k: _devkit_read_variable(persp, k, 3, 3) for k in ("R_rect_00", "R_rect_01")})
    out.update({c: np.concatenate([_devkit_read_variable(pose, c, 3, 4), last])
                for c in ("image_00", "image_01", "image_02", "image_03")})
    out["cam_to_velo"] = np.concatenate([np.loadtxt(cal / "calib_cam_to_velo.txt").reshape(3, 4), last])
    return out


def _monoscene_downsample(label: np.ndarray, ds: int = 8) -> np.ndarray:
    """MonoScene ``data/NYU/preprocess.py:102-143`` ``_downsample_label`` (its loop, over the blocks)."""
    small = tuple(n // ds for n in label.shape)
    out = np.zeros(small, dtype=np.uint8)
    for x in range(small[0]):
        for y in range(small[1]):
            for z in range(small[2]):
                b = label[x * ds:(x + 1) * ds, y * ds:(y + 1) * ds, z * ds:(z + 1) * ds].ravel()
                n0, n255 = int(np.sum(b == 0)), int(np.sum(b == 255))
                if n0 + n255 > 0.95 * ds ** 3:
                    out[x, y, z] = 0 if n0 > n255 else 255
                else:
                    out[x, y, z] = np.argmax(np.bincount(b[(b > 0) & (b < 255)].astype(int)))
    return out


@pytest.mark.slow
def test_synthetic_writer_output_as_the_official_tools_read_it(synthetic_kitti):
    """MonoScene's frame discovery and inputs (kitti_360_dataset.py:34-89, 142-237), SSCBench's split lists and
    the KITTI-360 devkit's calibration readers over what `data generate --format kitti360` writes."""
    from vg3s.data.kitti360 import SSCBENCH_CAM_TO_VELO, SSCBENCH_P, SSCBENCH_SPLITS, sequence_name

    root = synthetic_kitti
    cal = _devkit_calibration(root / "calibration")
    calib = load_kitti360_calib(root, apply_r_rect=True)
    np.testing.assert_allclose(cal["P_rect_00"][:3, :3], calib.K)
    np.testing.assert_allclose(cal["R_rect_00"], calib.R_rect)
    np.testing.assert_allclose(cal["cam_to_velo"], calib.cam_to_velo, atol=1e-9)
    np.testing.assert_allclose(cal["image_00"], calib.cam_to_pose, atol=1e-9)
    # the synthetic camera is the benchmark's (scaled to the image size): MonoScene's hard-coded matrices
    np.testing.assert_allclose(calib.cam_to_velo[:3], SSCBENCH_CAM_TO_VELO, atol=1e-9)
    np.testing.assert_allclose(calib.K * [[1408 / 88], [376 / 24], [1]], np.asarray(SSCBENCH_P)[:, :3], atol=1e-9)
    # image_01: the stereo partner, 0.6 m to the right in the rectified frame
    np.testing.assert_allclose(cal["P_rect_01"][0, 3], -0.6 * calib.K[0, 0])
    np.testing.assert_allclose((np.linalg.inv(cal["image_00"]) @ cal["image_01"])[:3, 3],
                               calib.R_rect.T @ [0.6, 0.0, 0.0], atol=1e-9)
    # MonoScene's discovery: its hard-coded sequence lists, voxels/*.bin, image and labels by the frame id
    scans = {}
    for split, numbers in SSCBENCH_SPLITS.items():
        for seq in (sequence_name(n) for n in numbers):
            scans[split] = scans.get(split, []) + sorted((root / "data_2d_raw" / seq / "voxels").glob("*.bin"))
    assert [len(scans["train"]), len(scans["val"]), len(scans["test"])] == [3, 1, 0]
    frames = {f.token: f for f in sscbench_frames(root, split_sequences(root, "train") + split_sequences(root, "val"))}
    for vox in scans["train"] + scans["val"]:
        seq, frame_id = vox.parent.parent.name, vox.stem
        img = np.asarray(Image.open(root / "data_2d_raw" / seq / "image_00/data_rect" / f"{frame_id}.png"))
        assert img.shape == (24, 88, 3)  # data generate writes SSCBench's 376 x 1408 by default (cli._KITTI_NATIVE)
        target = np.load(root / "preprocess/labels" / seq / f"{frame_id}_1_1.npy")
        target_1_8 = np.load(root / "preprocess/labels" / seq / f"{frame_id}_1_8.npy")
        f = frames[f"{seq}/{frame_id}"]
        np.testing.assert_array_equal(target, f.load_labels())  # the same labels as voxels/*.label + .invalid
        np.testing.assert_array_equal(target_1_8, _monoscene_downsample(target))
        occupied = unpack_bits(np.fromfile(vox, dtype=np.uint8)).reshape(KITTI360_SHAPE).astype(bool)
        invalid = np.fromfile(f.invalid_file, dtype=np.uint8).reshape(KITTI360_SHAPE).astype(bool)
        assert occupied.any() and not (occupied & invalid).any() and not (occupied & (target == 0)).any()
    # the train scenes went to SSCBench's train sequences 0000, 0002 in turn, the val scene to 0006
    assert split_sequences(root, "train") == [sequence_name(n) for n in (0, 2)]
    assert split_sequences(root, "val") == [sequence_name(6)]

