import numpy as np
import pytest
from synth_helpers import NATIVE, PC_RANGE, SEED, VOXEL

from vg3s.data.configs import GridConfig, SyntheticConfig
from vg3s.data.dataset import OccupancyDataset
from vg3s.data.geometry import CAMERA_NAMES
from vg3s.data.infos import INFO_NAMES, OCC_DIR
from vg3s.data.render import render_view
from vg3s.data.synthetic import render_frame, scene_seed
from vg3s.data.world import generate_scene
from vg3s.errors import DataError


def _scene(seed=SEED, index=0, frames=2):
    return generate_scene(seed, index, PC_RANGE, VOXEL, NATIVE, frames)


def test_generator_is_deterministic_per_seed_and_index():
    a, b = _scene(), _scene()
    np.testing.assert_array_equal(a.world.labels, b.world.labels)
    np.testing.assert_array_equal(a.world.noise, b.world.noise)
    np.testing.assert_array_equal(a.world.instance, b.world.instance)
    np.testing.assert_array_equal(a.world2global, b.world2global)
    for ca, cb in zip(a.rig, b.rig):
        np.testing.assert_array_equal(ca.cam2ego, cb.cam2ego)
    np.testing.assert_array_equal(render_view(a, 1, 3).rgb, render_view(b, 1, 3).rgb)
    assert not np.array_equal(a.world.labels, _scene(index=1).world.labels)
    assert not np.array_equal(a.world.labels, _scene(seed=SEED + 1).world.labels)


def test_rig_is_nuscenes_like():
    rig = _scene().rig
    assert [c.name for c in rig] == list(CAMERA_NAMES)
    fx = np.array([c.intrinsic[0, 0] for c in rig])
    assert fx[3] < 0.7 * np.delete(fx, 3).min()  # the back camera is the wide one
    yaw = [np.degrees(np.arctan2(c.cam2ego[1, 2], c.cam2ego[0, 2])) for c in rig]  # optical axis in the ego frame
    err = (np.array(yaw) - [0, -55, 55, 180, 110, -110] + 180) % 360 - 180
    assert np.abs(err).max() < 2.0


def test_every_class_and_some_noise_in_every_frame_of_a_split(tiny_root, grid):
    for split in ("train", "val"):
        ds = OccupancyDataset(tiny_root, INFO_NAMES[split], OCC_DIR, grid)
        for i in range(len(ds)):
            occ = ds[i]["occupancy"].numpy()
            counts = np.bincount(occ.ravel(), minlength=18)
            assert (counts[1:17] > 0).all(), f"{split}[{i}] misses classes {np.flatnonzero(counts[1:17] == 0) + 1}"
            occupied = counts[:17].sum()
            assert 0 < counts[0] < 0.02 * occupied  # a small share of noise voxels


def test_too_small_grid_is_rejected():
    with pytest.raises(DataError, match="at least 40 m wide"):
        generate_scene(0, 0, (-10, -10, -4, 10, 10, 4), 1.0, NATIVE)


def test_disk_round_trip_equals_in_memory_sample(tiny_root, grid):
    ds = OccupancyDataset(tiny_root, INFO_NAMES["train"], OCC_DIR, grid)
    scene = generate_scene(scene_seed(SEED, "train"), 0, PC_RANGE, VOXEL, NATIVE, 2)
    for frame in range(2):
        item = ds[frame]
        assert item["meta"]["scene"] == scene.token and item["meta"]["index"] == frame
        images, labels = render_frame(scene, frame, PC_RANGE, VOXEL)
        np.testing.assert_array_equal(item["occupancy"].numpy(), labels)
        for s in range(6):
            np.testing.assert_array_equal(
                np.round(item["images"][0, s].numpy().transpose(1, 2, 0) * 255).astype(np.uint8), images[s])
            lidar2world = scene.ego2world(frame) @ scene.lidar2ego
            k4 = np.eye(4)
            k4[:3, :3] = scene.rig[s].intrinsic
            want = k4 @ np.linalg.inv(scene.ego2world(frame) @ scene.rig[s].cam2ego) @ lidar2world
            np.testing.assert_allclose(item["lidar2img"][0, s].numpy(), want, rtol=1e-5, atol=1e-3)


def test_projection_agrees_with_the_rendered_cameras(tiny_root, grid):
    """Voxel centres projected with the loader's lidar2img land where the ray caster sees that voxel (or
    something in front of it), and every hit pixel lies inside the projection of the voxel it shows."""
    ds = OccupancyDataset(tiny_root, INFO_NAMES["train"], OCC_DIR, grid)
    item = ds[1]
    scene = generate_scene(scene_seed(SEED, "train"), 0, PC_RANGE, VOXEL, NATIVE, 2)
    occ = item["occupancy"].numpy()
    idx = np.argwhere(occ != 17)
    centres = np.asarray(PC_RANGE[:3]) + (idx + 0.5) * VOXEL
    lidar2world = scene.ego2world(1) @ scene.lidar2ego
    h, w = NATIVE
    for s in range(6):
        l2i = item["lidar2img"][0, s].numpy().astype(np.float64)
        view = render_view(scene, 1, s)
        cam_centre = (scene.ego2world(1) @ scene.rig[s].cam2ego)[:3, 3]
        # (1) forward check: nothing rendered lies behind a projected voxel centre
        p = centres @ l2i[:3, :3].T + l2i[:3, 3]
        d = p[:, 2]
        front = d > 0.5
        u, v = p[front, 0] / d[front], p[front, 1] / d[front]
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        cw = centres[front][inside] @ lidar2world[:3, :3].T + lidar2world[:3, 3]
        dist = np.linalg.norm(cw - cam_centre, axis=1)
        ray_depth = view.depth[v[inside].astype(int), u[inside].astype(int)]
        assert inside.sum() > 50
        assert (ray_depth <= dist + 1e-4).all(), f"{CAMERA_NAMES[s]}: a voxel centre projects onto farther content"
        # (2) backward check: each hit voxel inside the grid projects over the pixel, with the same label
        hit = view.voxel[..., 0] >= 0
        vv, uu = np.nonzero(hit)
        wc = scene.world.centers(view.voxel[vv, uu])
        lc = (wc - lidar2world[:3, 3]) @ lidar2world[:3, :3]  # world -> LiDAR
        g = np.floor((lc - np.asarray(PC_RANGE[:3])) / VOXEL).astype(int)
        ing = ((g >= 0) & (g < np.asarray(occ.shape))).all(axis=1)
        assert ing.sum() > 0.5 * len(ing)
        corners = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5], indexing="ij")).reshape(3, -1).T
        pc = (lc[ing, None, :] + corners[None] * VOXEL) @ l2i[:3, :3].T + l2i[:3, 3]
        ok = (pc[..., 2] > 0.05).all(axis=1)  # boxes entirely in front of the camera
        assert ok.mean() > 0.9
        uvc = pc[ok, :, :2] / pc[ok, :, 2:3]
        px = np.stack([uu[ing] + 0.5, vv[ing] + 0.5], axis=1)[ok]
        assert ((px >= uvc.min(axis=1) - 1e-3) & (px <= uvc.max(axis=1) + 1e-3)).all()
        got = occ[tuple(g[ing].T)]
        shown = view.labels[vv[ing], uu[ing]]
        assert (got[got != 0] == shown[got != 0]).all()


@pytest.mark.parametrize("pc_range, voxel, frames, scenes", [((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), 1.0, 4, 4),
                                                             ((-20.0, -24.0, -4.0, 20.0, 24.0, 4.0), 0.4, 3, 2)])
def test_every_class_in_every_frame_across_seeds(pc_range, voxel, frames, scenes):
    for index in range(scenes):
        scene = generate_scene(123, index, pc_range, voxel, (8, 16), frames)
        for f in range(frames):
            counts = np.bincount(scene.frame_labels(f, pc_range, voxel).ravel(), minlength=18)
            assert (counts[1:17] > 0).all(), f"scene {index} frame {f}: missing {np.flatnonzero(counts[1:17] == 0) + 1}"


def test_labels_are_surfaces_and_cameras_sit_in_free_space():
    scene = _scene(frames=2)
    occ = np.pad(scene.world.labels != 17, 1)
    enclosed = occ[1:-1, 1:-1, 1:-1].copy()
    for a in range(3):
        for d in (-1, 1):
            enclosed &= np.roll(occ, d, axis=a)[1:-1, 1:-1, 1:-1]
    assert not enclosed.any()
    for f in range(2):
        for cam in scene.rig:
            centre = (scene.ego2world(f) @ cam.cam2ego)[:3, 3]
            idx = np.floor((centre - scene.world.lower) / scene.world.voxel_size).astype(int)
            assert scene.world.labels[tuple(idx)] == 17


def test_ground_relief_beyond_the_street_flat_under_the_ego_and_closed():
    """The ground rises and falls beyond the street corridor, stays at z = 0 where the ego drives, and every
    step of a slope is a closed face (a camera cannot look under a raised column)."""
    tops = []
    for index in range(6):
        scene = _scene(index=index, frames=1)
        w = scene.world
        top = w.ground_top
        assert top is not None and top.shape == w.labels.shape[:2]
        base = int(np.floor(-w.lower[2] / w.voxel_size - 0.5))  # the layer just below z = 0
        ego = np.floor((scene.ego_positions[0, :2] - w.lower[:2]) / w.voxel_size).astype(int)
        assert (top[ego[0] - 3:ego[0] + 4, ego[1] - 1:ego[1] + 2] == base).all()
        occ = w.labels != 17
        above = np.arange(occ.shape[2]) > top[..., None]
        bare = ~(occ & above).any(axis=2)  # columns with nothing standing on them (objects may hollow a step)
        for axis in (0, 1):
            lo_top = np.minimum(top, np.roll(top, 1, axis=axis))  # the lower of two neighbouring tops
            for i, j in zip(*np.nonzero(top > lo_top)):
                if (axis == 0 and i == 0) or (axis == 1 and j == 0) or not bare[i, j]:
                    continue
                assert occ[i, j, lo_top[i, j] + 1:top[i, j] + 1].all(), f"scene {index}: open step at {(i, j)}"
        tops.append(top - base)
    rel = np.concatenate([t.ravel() for t in tops])
    assert (rel > 0).mean() > 0.1 and (rel < 0).mean() > 0.02  # embankments and cuttings both occur
    assert rel.max() <= 3 and rel.min() >= -2  # MAX_RISE / MAX_DROP at 1 m voxels


def test_a_cliff_in_the_relief_is_a_closed_wall():
    """A 3-voxel step: the higher column is filled down to just above the lower one's top."""
    from vg3s.data.lattice import WorldBuilder as _Builder

    b = _Builder(np.array([0.0, 0.0, -3.0]), (4, 3, 8), 1.0, np.random.default_rng(0))  # ground layer 2
    relief = np.zeros((4, 3), dtype=int)
    relief[2:] = 3
    b.set_relief(relief)
    b.ground(np.ones((4, 3), dtype=bool), 14)
    occ = b.labels != 17
    g = b.ground_k
    assert occ[:2, :, g].all() and not occ[:2, :, g + 1:].any()  # the low side: one surface layer
    assert occ[2, :, g + 1:g + 4].all() and not occ[2, :, :g + 1].any()  # the wall: from above the low top up
    assert occ[3, :, g + 3].all() and not occ[3, :, :g + 3].any()  # behind the wall: only the top
    assert b.base(2.5, 1.5, 0.0) == 3.0 and b.base(1.9, 1.5, 1.0) == 0.0  # objects take the lowest column


def test_parallel_generation_writes_the_same_dataset(tmp_path, monkeypatch):
    """Scenes generated by a process pool give the same files and info records as one process."""
    import pickle

    from vg3s.data.formats.nuscenes import writer as synthetic

    synth = SyntheticConfig(num_train=6, num_val=2, frames_per_scene=2, native_size=[48, 80])
    grid = GridConfig(list(PC_RANGE), VOXEL)
    monkeypatch.setattr(synthetic, "usable_cpus", lambda: 2)
    synthetic.generate_dataset(tmp_path / "pool", synth, grid, show_progress=False)
    monkeypatch.setattr(synthetic, "usable_cpus", lambda: 1)
    synthetic.generate_dataset(tmp_path / "serial", synth, grid, show_progress=False)
    files = sorted(p.relative_to(tmp_path / "serial") for p in (tmp_path / "serial").rglob("*.*")
                   if p.name != "manifest.json")
    assert files and files == sorted(p.relative_to(tmp_path / "pool") for p in (tmp_path / "pool").rglob("*.*")
                                     if p.name != "manifest.json")
    for rel in files:
        a, b = (tmp_path / "serial" / rel), (tmp_path / "pool" / rel)
        if rel.suffix == ".pkl":  # equal records; the byte stream differs in pickle's memo of shared dicts
            assert pickle.loads(a.read_bytes()) == pickle.loads(b.read_bytes())
        else:
            assert a.read_bytes() == b.read_bytes(), rel
