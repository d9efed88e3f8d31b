"""The PLY exports read back with plyfile: the 3DGS layout and values, the voxel mesh's culled, outward faces."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from tests.viz.conftest import EMPTY, GRID, SPEC, gaussians
from vg3s.errors import ConfigError
from vg3s.interfaces import GaussianSet
from vg3s.occupancy.anchors import quaternion_to_rotation
from vg3s.viz.ply import SH_C0, write_gaussian_ply, write_voxel_ply
from vg3s.viz.scene import SampleGaussians
from vg3s.viz.voxels import DIRECTIONS, class_faces, face_corners

plyfile = pytest.importorskip("plyfile")

#: graphdeco-inria's save_ply property order, without f_rest (degree 0 only)
GS_PROPERTIES = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                 "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def test_gaussian_ply_has_the_3dgs_layout_and_pre_activation_values(tmp_path):
    g = gaussians(50)
    ply = plyfile.PlyData.read(str(write_gaussian_ply(g, SPEC, tmp_path / "g.ply")))
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    assert names == GS_PROPERTIES + ["label"] + [f"sem_{k}" for k in range(SPEC.num_logits)]
    assert all(p.val_dtype in ("f4", "float32", "float") for p in v.properties if p.name != "label")
    assert ply.byte_order == "<" and not ply.text and "class 3 blue" in ply.comments
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), g.means, rtol=1e-6)
    np.testing.assert_allclose(np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1)), g.scales, rtol=1e-5)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), g.opacities, rtol=1e-5)
    np.testing.assert_allclose(np.stack([v[f"rot_{i}"] for i in range(4)], 1), g.rotations, rtol=1e-6)
    rgb = 0.5 + SH_C0 * np.stack([v[f"f_dc_{i}"] for i in range(3)], 1)
    np.testing.assert_allclose(rgb, SPEC.palette()[g.labels] / 255.0, atol=1e-6)
    assert (v["label"] == g.labels).all()
    np.testing.assert_allclose(np.stack([v[f"sem_{k}"] for k in range(SPEC.num_logits)], 1), g.probs, rtol=1e-6)
    assert (np.stack([v["nx"], v["ny"], v["nz"]]) == 0).all()


def test_gaussian_ply_threshold_keeps_the_opaque_ones(tmp_path):
    g = gaussians(200)
    v = plyfile.PlyData.read(str(write_gaussian_ply(g, SPEC, tmp_path / "g.ply", min_opacity=0.5)))["vertex"]
    assert len(v.data) == int((g.opacities >= 0.5).sum()) and 0 < len(v.data) < 200
    assert (1 / (1 + np.exp(-v["opacity"])) >= 0.5 - 1e-6).all()


def test_rotation_is_w_first_as_the_decoder_uses_it():
    """A 90-degree turn about z, (w, x, y, z) = (cos 45, 0, 0, sin 45): the PLY's rot_0 is w, and the decoder's
    rotation matrix of the exported quaternion maps x to y."""
    c = np.sqrt(0.5)
    q = torch.tensor([[[2 * c, 0.0, 0.0, 2 * c]]])  # not unit: SampleGaussians normalises
    gs = GaussianSet(torch.zeros(1, 1, 3), torch.ones(1, 1, 3), q, torch.ones(1, 1), torch.zeros(1, 1, SPEC.num_logits))
    g = SampleGaussians.of(gs)
    np.testing.assert_allclose(g.rotations[0], [c, 0, 0, c], rtol=1e-6)
    r = quaternion_to_rotation(torch.from_numpy(g.rotations)).numpy()[0]
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(g.probs, 1 / SPEC.num_logits)  # softmax of zero logits


def _mesh(labels, tmp_path):
    return plyfile.PlyData.read(str(write_voxel_ply(labels, SPEC, GRID, tmp_path / "v.ply")))


@pytest.mark.parametrize(("cells", "faces"), [([(3, 3, 1)], 6), ([(3, 3, 1), (4, 3, 1)], 10),
                                              ([(3, 3, 1), (5, 3, 1)], 12),
                                              ([(x, y, z) for x in (3, 4) for y in (3, 4) for z in (1, 2)], 24)])
def test_voxel_mesh_drops_the_faces_neighbours_share(tmp_path, cells, faces):
    labels = np.full(GRID.shape, EMPTY, dtype=np.uint8)
    for i, c in enumerate(cells):
        labels[c] = 1 + i % 3  # neighbours of different classes still hide their shared face
    ply = _mesh(labels, tmp_path)
    assert len(ply["face"].data) == faces and len(ply["vertex"].data) == 4 * faces


def test_voxel_mesh_is_in_metres_coloured_and_faces_point_out(tmp_path):
    labels = np.full(GRID.shape, EMPTY, dtype=np.uint8)
    labels[0, 15, 3] = 3  # the grid's corner voxel: x in [-8, -7], y in [7, 8], z in [1, 2]
    labels[5, 5, 0] = 0  # ignored (noise) and empty voxels are not drawn
    ply = _mesh(labels, tmp_path)
    v = ply["vertex"]
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    assert xyz.min(0).tolist() == [-8, 7, 1] and xyz.max(0).tolist() == [-7, 8, 2]
    assert (np.stack([v["red"], v["green"], v["blue"]], 1) == [0, 0, 255]).all()
    assert (ply["face"]["label"] == 3).all()
    centre = np.array([-7.5, 7.5, 1.5])
    for quad in ply["face"]["vertex_indices"]:
        p = xyz[quad]
        normal = np.cross(p[1] - p[0], p[2] - p[0])
        assert np.dot(normal, p.mean(0) - centre) > 0  # counter-clockwise seen from outside


def test_face_corner_tables_wind_outwards():
    for axis, sign in DIRECTIONS:
        p = face_corners(axis, sign)
        normal = np.cross(p[1] - p[0], p[2] - p[0])
        assert np.argmax(np.abs(normal)) == axis and np.sign(normal[axis]) == sign


def test_class_faces_drop_only_faces_between_voxels_of_one_class():
    labels = np.full(GRID.shape, EMPTY, dtype=np.uint8)
    labels[4:7, 4:7, 0:3] = 2
    index, mask = class_faces(labels, SPEC)[2]
    centre = np.ravel_multi_index((5, 5, 1), GRID.shape)
    assert len(index) == 26 and centre not in index  # the enclosed centre has no face to show
    assert int(np.unpackbits(mask).sum()) == 6 * 9  # a 3 x 3 x 3 block's surface
    labels[5, 5, 2] = 3  # the centre's top neighbour is another class: hiding it in the viewer shows the centre
    faces = class_faces(labels, SPEC)
    index, mask = faces[2]
    top = DIRECTIONS.index((2, 1))
    assert mask[list(index).index(centre)] == 1 << top
    assert faces[3][1].tolist() == [0b111111]  # all its neighbours are another class or free


def test_without_plyfile_the_error_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "plyfile", None)
    with pytest.raises(ConfigError, match=r"pip install 'vg3s\[viz\]'.*predict\.ply=false"):
        write_gaussian_ply(gaussians(3), SPEC, tmp_path / "g.ply")
    assert not list(tmp_path.iterdir())
