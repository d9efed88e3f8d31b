"""PLY exports: the Gaussians in the 3D Gaussian Splatting layout, and the occupancy as a voxel surface mesh.

Gaussians (one ``vertex`` element, binary little-endian float32, the property order of graphdeco-inria's
``save_ply``, which its SIBR viewer, SuperSplat and most web splat viewers read)::

    x y z  nx ny nz (zeros)  f_dc_0 f_dc_1 f_dc_2  opacity  scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3
    label  sem_0 .. sem_{C-1}

stored pre-activation as those viewers expect: ``opacity`` is a logit, ``scale_i`` are log standard deviations
(metres), ``rot`` is the quaternion ``(w, x, y, z)``, and ``f_dc`` is the degree-0 spherical-harmonics
coefficient of the class colour, ``(rgb - 0.5) / C0``. No higher SH terms (``f_rest_*``): the colour is the
class's, the same from every side. ``label`` (uchar) is the most probable class and ``sem_k`` its
probability of label ``k``; ``comment class k NAME`` header lines name the labels.

Voxels: one quad per face of a drawn voxel that no other drawn voxel covers (``vertex``: ``x y z red green
blue``, four per quad so each keeps its class colour; ``face``: ``vertex_indices`` and ``label``), metres in
the LiDAR / ego frame.

Written with ``plyfile`` (GPL-3.0, hence the optional extra ``vg3s[viz]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vg3s.data.labels import LabelSpec
from vg3s.errors import ConfigError
from vg3s.fileio import atomic_path
from vg3s.interfaces import VoxelGrid
from vg3s.viz.scene import SampleGaussians
from vg3s.viz.voxels import voxel_faces

__all__ = ["SH_C0", "require_plyfile", "write_gaussian_ply", "write_voxel_ply", "gaussian_vertices"]

#: the degree-0 real spherical harmonic, 1 / (2 sqrt(pi)): rgb = 0.5 + SH_C0 * f_dc
SH_C0 = 0.28209479177387814
#: opacities are clipped to [EPS, 1 - EPS] before the logit (an opacity of exactly 0 or 1 has none)
_EPS = 1e-6


def require_plyfile():
    """The ``plyfile`` module, or a :class:`ConfigError` saying how to install it."""
    try:
        import plyfile
    except ImportError:
        raise ConfigError("the PLY exports need the plyfile package: pip install 'vg3s[viz]' (plyfile is GPL-3.0, "
                          "so vg3s does not require it), or set predict.ply=false") from None
    return plyfile


def _comments(spec: LabelSpec) -> list[str]:
    names = [f"class {k} {n.replace(' ', '_')}" for k, n in enumerate(spec.class_names)]
    return ["vg3s", f"labels {spec.name}", *names]


def gaussian_vertices(gaussians: SampleGaussians, spec: LabelSpec) -> np.ndarray:
    """The structured ``[J]`` vertex array of the 3DGS layout (see the module docstring)."""
    j, c = gaussians.probs.shape
    if c != spec.num_logits:
        raise ValueError(f"Gaussians carry {c} class probabilities but {spec.name} has {spec.num_logits} classes")
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    v = np.zeros(j, dtype=[(n, "<f4") for n in names] + [("label", "u1")] + [(f"sem_{k}", "<f4") for k in range(c)])
    labels = gaussians.labels
    rgb = spec.palette()[labels].astype(np.float64) / 255.0
    op = np.clip(gaussians.opacities.astype(np.float64), _EPS, 1.0 - _EPS)
    cols = {"x": gaussians.means[:, 0], "y": gaussians.means[:, 1], "z": gaussians.means[:, 2],
            "opacity": np.log(op / (1.0 - op))}
    for i in range(3):
        cols[f"f_dc_{i}"] = (rgb[:, i] - 0.5) / SH_C0
        cols[f"scale_{i}"] = np.log(gaussians.scales[:, i])
    for i in range(4):
        cols[f"rot_{i}"] = gaussians.rotations[:, i]
    for k in range(c):
        cols[f"sem_{k}"] = gaussians.probs[:, k]
    for n, col in cols.items():
        v[n] = col
    v["label"] = labels
    return v


def _write(elements: list, spec: LabelSpec, path: str | Path) -> Path:
    plyfile = require_plyfile()
    path = Path(path)
    with atomic_path(path) as tmp:
        plyfile.PlyData(elements, text=False, byte_order="<", comments=_comments(spec)).write(str(tmp))
    return path


def write_gaussian_ply(gaussians: SampleGaussians, spec: LabelSpec, path: str | Path,
                       min_opacity: float = 0.0) -> Path:
    """Write the Gaussians with opacity >= ``min_opacity`` as a 3DGS PLY (atomically); returns ``path``."""
    plyfile = require_plyfile()
    v = gaussian_vertices(gaussians.above(min_opacity), spec)
    return _write([plyfile.PlyElement.describe(v, "vertex")], spec, path)


def write_voxel_ply(labels: np.ndarray, spec: LabelSpec, grid: VoxelGrid, path: str | Path) -> Path:
    """Write the drawn voxels of ``labels [X, Y, Z]`` as a culled quad mesh coloured by class (atomically)."""
    plyfile = require_plyfile()
    corners, face_labels = voxel_faces(labels, spec, grid)
    f = len(face_labels)
    vert = np.zeros(4 * f, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                  ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    xyz = corners.reshape(-1, 3)
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rgb = np.repeat(spec.palette()[face_labels], 4, axis=0)
    vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    faces = np.empty(f, dtype=[("vertex_indices", "<i4", (4,)), ("label", "u1")])
    faces["vertex_indices"] = np.arange(4 * f, dtype=np.int32).reshape(f, 4)
    faces["label"] = face_labels
    return _write([plyfile.PlyElement.describe(vert, "vertex"),
                   plyfile.PlyElement.describe(faces, "face", len_types={"vertex_indices": "u1"})], spec, path)
