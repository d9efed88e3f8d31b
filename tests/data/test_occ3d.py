"""Occ3D-nuScenes: a hand-made miniature dataset in the documented format, malformed files, the synthetic writer."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from vg3s.data.configs import SyntheticConfig
from vg3s.data.geometry import CAMERA_NAMES
from vg3s.data.occ3d import (
    BEVDET_INFO_NAMES,
    OCC3D_PC_RANGE,
    OCC3D_SHAPE,
    OCC3D_VOXEL_SIZE,
    SPARSEOCC_INFO_NAMES,
    load_bevdet_infos,
    load_occ3d_labels,
    occ3d_frames,
    occ3d_ray_origins,
)
from vg3s.errors import DataError

# camera looking along ego +x: camera x right = ego -y, y down = ego -z, z forward = ego +x
CAM_ROT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAM_QUAT = [0.5, -0.5, 0.5, -0.5]  # the same rotation as a (w, x, y, z) quaternion
K = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])


def _rz(theta: float) -> tuple[np.ndarray, list[float]]:
    """Rotation about z as a matrix and as a quaternion (w, x, y, z)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]


def _labels(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    sem = np.full(OCC3D_SHAPE, 17, dtype=np.uint8)
    sem[:, :, 2] = 11  # road
    sem[rng.random(OCC3D_SHAPE) < 0.01] = rng.integers(0, 17)
    lidar = (rng.random(OCC3D_SHAPE) < 0.3).astype(np.uint8)
    camera = lidar & (rng.random(OCC3D_SHAPE) < 0.5).astype(np.uint8)
    return {"semantics": sem, "mask_lidar": lidar, "mask_camera": camera}


def _quat_matrix(q) -> np.ndarray:
    """pyquaternion's ``Quaternion(w, x, y, z).rotation_matrix`` (unit quaternions)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rt(q, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _quat_matrix(q), t
    return m


def _info(token: str, scene: str, t: int, ego_x: float, style: str) -> dict:
    """One key frame as BEVDet's create_data_bevdet.py writes it (mmdet3d nuscenes_converter + occ_path); the
    ego drives ``ego_x`` metres along its heading (0.2 rad in the global frame)."""
    e_rot, e_q = _rz(0.2)
    lidar2ego_t, lidar2ego_q = [0.985793, 0.0, 1.84019], [math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)]
    ego2global_t = [100.0 + ego_x * math.cos(0.2), 50.0 + ego_x * math.sin(0.2), 0.0]
    lidar2global = _rt(e_q, ego2global_t) @ _rt(lidar2ego_q, lidar2ego_t)
    cams = {}
    for i, name in enumerate(CAMERA_NAMES):
        # the ego moved 0.3 m along its x between the LiDAR and this camera
        cam_ego_t = [100.0 + (ego_x + 0.3) * math.cos(0.2), 50.0 + (ego_x + 0.3) * math.sin(0.2), 0.0]
        # mmdet3d's obtain_sensor2top: camera -> its ego -> global -> the key frame's ego -> LiDAR
        c2l = np.linalg.inv(lidar2global) @ _rt(e_q, cam_ego_t) @ _rt(CAM_QUAT, [1.7, 0.0, 1.5])
        cams[name] = {
            "data_path": f"./data/nuscenes/samples/{name}/{token}__{name}.jpg", "type": name,
            "sample_data_token": f"{token}{i}", "timestamp": t + 10_000 * i,
            "sensor2ego_translation": [1.7, 0.0, 1.5], "sensor2ego_rotation": CAM_QUAT,
            "ego2global_translation": cam_ego_t, "ego2global_rotation": e_q, "cam_intrinsic": K.copy(),
            "sensor2lidar_rotation": c2l[:3, :3], "sensor2lidar_translation": c2l[:3, 3],
        }
    info = {
        "lidar_path": f"./data/nuscenes/samples/LIDAR_TOP/{token}.pcd.bin", "token": token, "sweeps": [],
        "cams": cams, "lidar2ego_translation": lidar2ego_t, "lidar2ego_rotation": lidar2ego_q,
        "ego2global_translation": ego2global_t, "ego2global_rotation": e_q, "timestamp": t,
        "gt_boxes": np.zeros((0, 7)), "gt_names": np.array([], dtype="<U10"), "valid_flag": np.zeros(0, bool),
        "ann_infos": ([], []), "scene_token": f"tok-{scene}",
    }
    if style == "bevdet":
        info.update(scene_name=scene, occ_path=f"./data/nuscenes/gts/{scene}/{token}")
    else:  # the Occ3D challenge's converter: the label file, relative to the root
        info["occ_gt_path"] = f"gts/{scene}/{token}/labels.npz"
    return info


@pytest.fixture(scope="module")
def mini_occ3d(tmp_path_factory):
    """Two samples of one scene (+ one in challenge style), written with numpy / pickle from the format."""
    tmp_path = tmp_path_factory.mktemp("occ3d")
    labels = {}
    entries = [("tokb", "scene-0001", 1_500_000, 4.0, "bevdet"), ("toka", "scene-0001", 1_000_000, 0.0, "bevdet"),
               ("tokc", "scene-0002", 9_000_000, 0.0, "challenge")]
    for n, (token, scene, *_r) in enumerate(entries):
        labels[token] = _labels(n)
        d = tmp_path / "gts" / scene / token
        d.mkdir(parents=True)
        np.savez_compressed(d / "labels.npz", **labels[token])
    infos = [_info(*e) for e in entries]
    with open(tmp_path / "bevdetv2-nuscenes_infos_val.pkl", "wb") as f:
        pickle.dump({"infos": infos, "metadata": {"version": "v1.0-trainval"}}, f)
    return tmp_path, labels


def test_labels_and_frames_read_back(mini_occ3d):
    root, labels = mini_occ3d
    frames = occ3d_frames(load_bevdet_infos(root / "bevdetv2-nuscenes_infos_val.pkl"), root)
    assert [f.token for f in frames] == ["toka", "tokb", "tokc"]  # by scene, then time
    assert [f.scene_name for f in frames] == ["scene-0001", "scene-0001", "scene-0002"]
    for f in frames:
        assert f.label_file == root / "gts" / f.scene_name / f.token / "labels.npz"
        got, want = f.load_labels(), labels[f.token]
        assert got.semantics.dtype == np.uint8 and got.mask_camera.dtype == bool
        np.testing.assert_array_equal(got.semantics, want["semantics"])
        np.testing.assert_array_equal(got.mask_lidar, want["mask_lidar"].astype(bool))
        np.testing.assert_array_equal(got.mask_camera, want["mask_camera"].astype(bool))
        assert f.image_files == tuple(root / "samples" / c / f"{f.token}__{c}.jpg" for c in CAMERA_NAMES)
    # SparseOcc's layout: <gts_dir>/<scene_name>/<token>/labels.npz (info without occ paths)
    infos = load_bevdet_infos(root / "bevdetv2-nuscenes_infos_val.pkl")[:2]
    for i in infos:
        del i["occ_path"]
    assert occ3d_frames(infos, root, gts_dir="gts")[0].label_file == root / "gts/scene-0001/toka/labels.npz"


def _sparseocc_info(info: dict) -> dict:
    """``info`` as SparseOcc's ``gen_sweep_info.py`` leaves it: each camera gains ``sensor2global_*`` (row-vector
    rotation, :28-29) and loses ``sensor2ego_*`` / ``ego2global_*`` (:58-63); no label path, no scene name."""
    info = {k: v for k, v in info.items() if k not in ("scene_name", "occ_path", "occ_gt_path")}
    cams = {}
    for name, cam in info["cams"].items():
        s2e, e2g = _quat_matrix(cam["sensor2ego_rotation"]), _quat_matrix(cam["ego2global_rotation"])
        cam = dict(cam, sensor2global_rotation=s2e.T @ e2g.T,
                   sensor2global_translation=np.asarray(cam["sensor2ego_translation"]) @ e2g.T
                   + np.asarray(cam["ego2global_translation"]))
        for k in ("sensor2ego_translation", "sensor2ego_rotation", "ego2global_translation", "ego2global_rotation"):
            del cam[k]
        cams[name] = cam
    return dict(info, cams=cams)


def _sparseocc_lidar2img(cam: dict) -> np.ndarray:
    """SparseOcc ``loaders/nuscenes_occ_dataset.py:93-103``: LiDAR -> pixels from ``sensor2lidar_*``."""
    lidar2cam_r = np.linalg.inv(cam["sensor2lidar_rotation"])
    lidar2cam_t = cam["sensor2lidar_translation"] @ lidar2cam_r.T
    lidar2cam_rt = np.eye(4)
    lidar2cam_rt[:3, :3] = lidar2cam_r.T
    lidar2cam_rt[3, :3] = -lidar2cam_t
    viewpad = np.eye(4)
    viewpad[:3, :3] = cam["cam_intrinsic"]
    return viewpad @ lidar2cam_rt.T


def _sparseocc_sweep_lidar2img(info: dict, cam: dict) -> np.ndarray:
    """SparseOcc ``loaders/pipelines/loading.py:13-35`` ``compose_lidar2img``: a (sweep) camera's
    ``sensor2global_*`` -> pixels, from the current key frame's LiDAR."""
    inv = np.linalg.inv
    e2g_r, l2e_r = _quat_matrix(info["ego2global_rotation"]), _quat_matrix(info["lidar2ego_rotation"])
    r = cam["sensor2global_rotation"] @ (inv(e2g_r).T @ inv(l2e_r).T)
    t = cam["sensor2global_translation"] @ (inv(e2g_r).T @ inv(l2e_r).T)
    t = t - (np.asarray(info["ego2global_translation"]) @ (inv(e2g_r).T @ inv(l2e_r).T)
             + np.asarray(info["lidar2ego_translation"]) @ inv(l2e_r).T)
    return _sparseocc_lidar2img({"sensor2lidar_rotation": r.T, "sensor2lidar_translation": t,
                                 "cam_intrinsic": cam["cam_intrinsic"]})


def test_sparseocc_infos_and_label_tree(mini_occ3d, tmp_path):
    """SparseOcc's info pickles (cameras with sensor2lidar_* only, no scene_name) over its label tree
    data/nuscenes/occ3d/<scene>/<token>/labels.npz: the scene is found by globbing, the projection is SparseOcc's."""
    root, labels = mini_occ3d
    bevdet = load_bevdet_infos(root / "bevdetv2-nuscenes_infos_val.pkl")
    for token, scene in (("toka", "scene-0001"), ("tokb", "scene-0001"), ("tokc", "scene-0002")):
        d = tmp_path / "occ3d" / scene / token
        d.mkdir(parents=True)
        np.savez_compressed(d / "labels.npz", **labels[token])
    with open(tmp_path / "nuscenes_infos_val_sweep.pkl", "wb") as f:
        pickle.dump({"infos": [_sparseocc_info(i) for i in bevdet], "metadata": {"version": "v1.0-trainval"}}, f)
    infos = load_bevdet_infos(tmp_path / "nuscenes_infos_val_sweep.pkl")
    assert all("sensor2ego_rotation" not in c and "scene_name" not in i for i in infos for c in i["cams"].values())
    frames = occ3d_frames(infos, tmp_path, gts_dir="occ3d")
    want = occ3d_frames(bevdet, root)
    assert [(f.token, f.scene_name) for f in frames] == [(f.token, f.scene_name) for f in want]
    assert frames[0].label_file == tmp_path / "occ3d/scene-0001/toka/labels.npz"
    np.testing.assert_array_equal(frames[2].load_labels().semantics, labels["tokc"]["semantics"])
    by_token = {i["token"]: i for i in infos}
    for f, w in zip(frames, want):
        np.testing.assert_allclose(f.ego2img, w.ego2img, rtol=1e-9, atol=1e-6)  # BEVDet's chain, the same pixels
        info = by_token[f.token]
        for c, name in enumerate(CAMERA_NAMES):
            np.testing.assert_allclose(f.lidar2img[c], _sparseocc_lidar2img(info["cams"][name]), atol=1e-6)
            np.testing.assert_allclose(f.lidar2img[c], _sparseocc_sweep_lidar2img(info, info["cams"][name]),
                                       atol=1e-6)
    # a token without its label file in the tree: the error names the directory and the setting
    (tmp_path / "occ3d/scene-0002/tokc/labels.npz").unlink()
    with pytest.raises(DataError, match=r"no 'scene_name', and no .*occ3d/<scene>/tokc/labels.npz.*data.gts_dir"):
        occ3d_frames(infos, tmp_path, gts_dir="occ3d")
    with pytest.raises(DataError, match="data.gts_dir=occ3d"):
        occ3d_frames(infos, tmp_path)
    del infos[0]["cams"]["CAM_BACK"]["sensor2lidar_rotation"]
    with pytest.raises(DataError, match=r"camera CAM_BACK needs its pose.*\(SparseOcc\)"):
        occ3d_frames(infos, tmp_path, gts_dir="occ3d")


def test_ego2img_matches_a_hand_projection(mini_occ3d):
    root, _ = mini_occ3d
    f = occ3d_frames(load_bevdet_infos(root / "bevdetv2-nuscenes_infos_val.pkl"), root)[0]
    p_ego = np.array([12.0, -2.0, 0.5])  # a point in the key frame's ego (label) frame
    r, _ = _rz(0.2)
    p_global = r @ p_ego + [100.0, 50.0, 0.0]
    cam_ego = np.array([100.0 + 0.3 * math.cos(0.2), 50.0 + 0.3 * math.sin(0.2), 0.0])
    p_cam = CAM_ROT.T @ (r.T @ (p_global - cam_ego) - [1.7, 0.0, 1.5])
    u, v = K[0, 0] * p_cam[0] / p_cam[2] + K[0, 2], K[1, 1] * p_cam[1] / p_cam[2] + K[1, 2]
    h = f.ego2img[0] @ np.append(p_ego, 1.0)
    assert h[2] == pytest.approx(p_cam[2]) and p_cam[2] == pytest.approx(12.0 - 1.7 - 0.3)
    assert (h[0] / h[2], h[1] / h[2]) == (pytest.approx(u), pytest.approx(v))
    # the LiDAR-frame projection sees the same point at the same pixel
    p_lidar = np.linalg.inv(f.lidar2ego) @ np.append(p_ego, 1.0)
    hl = f.lidar2img[0] @ p_lidar
    assert (hl[0] / hl[2], hl[1] / hl[2]) == (pytest.approx(u), pytest.approx(v))
    # RayIoU origins: the two key frames' LiDAR positions in tok a's ego frame
    np.testing.assert_allclose(occ3d_ray_origins(occ3d_frames(load_bevdet_infos(
        root / "bevdetv2-nuscenes_infos_val.pkl"), root), 0), [[0.985793, 0, 1.84019], [4.985793, 0, 1.84019]],
        atol=1e-5)


@pytest.mark.parametrize("bad, match", [
    (lambda d: d.pop("mask_camera"), r"lack the field\(s\) \['mask_camera'\]"),
    (lambda d: d.update(semantics=d["semantics"][:, :, :8]), r"'semantics' has shape \[200, 200, 8\]"),
    (lambda d: d.update(semantics=d["semantics"].astype(np.int32)), r"'semantics' has dtype int32"),
    (lambda d: d.update(mask_lidar=d["mask_lidar"] * 3), r"'mask_lidar' must be a 0 / 1 mask"),
    (lambda d: d["semantics"].__setitem__((0, 0, 0), 40), r"labels 0..17"),
])
def test_malformed_label_files(tmp_path, bad, match):
    d = _labels(0)
    bad(d)
    np.savez_compressed(tmp_path / "labels.npz", **d)
    with pytest.raises(DataError, match=match) as e:
        load_occ3d_labels(tmp_path / "labels.npz", "tokx")
    assert "tokx" in str(e.value) and "labels.npz" in str(e.value)


def test_corrupt_or_missing_label_file_and_bad_infos(tmp_path, mini_occ3d):
    (tmp_path / "labels.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataError, match="corrupt"):
        load_occ3d_labels(tmp_path / "labels.npz")
    with pytest.raises(DataError, match="do not exist"):
        load_occ3d_labels(tmp_path / "none.npz")
    root, _ = mini_occ3d
    infos = load_bevdet_infos(root / "bevdetv2-nuscenes_infos_val.pkl")
    del infos[0]["cams"]["CAM_BACK"]
    with pytest.raises(DataError, match="sample tokb has cameras"):
        occ3d_frames(infos, root, source="x.pkl")
    infos = load_bevdet_infos(root / "bevdetv2-nuscenes_infos_val.pkl")
    infos[1]["cams"]["CAM_FRONT"]["cam_intrinsic"] = np.eye(2)
    with pytest.raises(DataError, match="toka camera CAM_FRONT: 'cam_intrinsic'"):
        occ3d_frames(infos, root)
    infos[1]["cams"]["CAM_FRONT"]["cam_intrinsic"] = K
    infos[1]["ego2global_rotation"] = [1.0, 0.0]
    with pytest.raises(DataError, match="'ego2global_rotation' must be 4 finite numbers"):
        occ3d_frames(infos, root)
    del infos[1]["occ_path"]
    infos[1]["ego2global_rotation"] = [1.0, 0.0, 0.0, 0.0]
    with pytest.raises(DataError, match="neither 'occ_path'"):
        occ3d_frames(infos, root)
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump({"infos": [print]}, f)
    with pytest.raises(DataError, match="not a safe info pickle"):
        load_bevdet_infos(tmp_path / "evil.pkl")
    with open(tmp_path / "list.pkl", "wb") as f:
        pickle.dump([1, 2], f)
    with pytest.raises(DataError, match="'infos' list"):
        load_bevdet_infos(tmp_path / "list.pkl")


def test_synthetic_writer_round_trip(tmp_path, capsys):
    from vg3s.data.cli import main

    # python -m vg3s data generate --format occ3d
    root = tmp_path / "occ3d"
    assert main(["generate", "--format", "occ3d", "--out", str(root), "--num-train", "2", "--num-val", "1",
                 "--frames-per-scene", "2", "--seed", "3", "--native-size", "24", "40"]) == 0
    assert "occ3d layout" in capsys.readouterr().out and (root / "manifest.json").is_file()
    synth = SyntheticConfig(num_train=2, num_val=1, frames_per_scene=2, seed=3, native_size=[24, 40])
    frames = {s: occ3d_frames(load_bevdet_infos(root / BEVDET_INFO_NAMES[s]), root) for s in ("train", "val")}
    assert [len(frames["train"]), len(frames["val"])] == [2, 1]
    f = frames["train"][0]
    lab = f.load_labels()
    assert all(p.is_file() for p in f.image_files)
    occupied = lab.semantics != 17
    # the camera mask is what the cameras can see: every occupied voxel it holds is on a visible surface, it
    # covers much of the free space around the car and, being occluded behind surfaces, not all of the grid
    assert 0.02 < lab.mask_camera.mean() < 0.6 and (lab.mask_camera & occupied).any()
    assert not lab.mask_camera[:, :, 0].all()
    # the voxel under the front camera, right in front of it, is seen; the ground under the car is not
    assert lab.mask_camera[int((1.7 + 1.0 + 40) / 0.4), 100, int((1.5 + 1) / 0.4)]
    assert lab.mask_lidar.any() and set(np.unique(lab.semantics)) >= {11, 17}
    # cameras project the ground correctly: the road voxel straight ahead is on the image's lower half
    ahead = np.array([-40 + 0.4 * (140 + 0.5), 0.2, 0.0, 1.0])
    h = f.ego2img[CAMERA_NAMES.index("CAM_FRONT")] @ ahead
    assert h[2] > 0 and 0 <= h[0] / h[2] < 40 and 12 <= h[1] / h[2] < 24
    assert occ3d_ray_origins(frames["train"], 1).shape == (2, 3)
    # the labels read back are the world's, in the second key frame's ego grid (a shifted slice of the scene's)
    from vg3s.data.export import frame_labels_in, generation_range, split_scenes

    gen = generation_range(OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE, np.eye(4))
    _, scene = next(split_scenes(synth, "train", gen, OCC3D_VOXEL_SIZE, (24, 40)))
    np.testing.assert_array_equal(frames["train"][1].load_labels().semantics,
                                  frame_labels_in(scene, 1, np.eye(4), OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE))
    # SparseOcc reads the same world: its info file names, its label directory (scenes by glob,
    # nuscenes_occ_dataset.py:25-33), its projections, and mmdet3d's get_ann_info fields
    with open(root / SPARSEOCC_INFO_NAMES["train"], "rb") as fh:
        sparse = pickle.load(fh)  # our own file (SparseOcc: mmcv.load)
    infos = sorted(sparse["infos"], key=lambda e: e["timestamp"])  # mmdet3d NuScenesDataset.load_annotations
    token2scene = {p.parts[-2]: p.parts[-3] for p in (root / "occ3d").glob("*/*/*.npz")}
    by_token = {fr.token: fr for fr in frames["train"]}
    for info in infos:
        fr = by_token[info["token"]]
        label = root / "occ3d" / token2scene[info["token"]] / info["token"] / "labels.npz"
        np.testing.assert_array_equal(np.load(label)["semantics"], fr.load_labels().semantics)
        for c, name in enumerate(CAMERA_NAMES):
            cam = info["cams"][name]
            assert (root / cam["data_path"]).is_file()
            np.testing.assert_allclose(_sparseocc_lidar2img(cam), fr.lidar2img[c], atol=1e-6)
            np.testing.assert_allclose(_sparseocc_sweep_lidar2img(info, cam), fr.lidar2img[c], atol=1e-6)
        mask = info["num_lidar_pts"] > 0  # get_ann_info without use_valid_flag
        boxes = np.concatenate([info["gt_boxes"][mask], info["gt_velocity"][mask]], axis=-1)
        assert boxes.shape == (0, 9) and info["gt_names"][mask].shape == (0,) and info["valid_flag"].dtype == bool
        assert info["ann_infos"] == ([], []) and info["sweeps"] == []
    # the Occ3D grid is fixed: a grid option is an error, not silently ignored
    with pytest.raises(DataError, match="fixed label grid"):
        main(["generate", "--format", "kitti360", "--out", str(tmp_path / "k"), "--voxel-size", "0.5"])
