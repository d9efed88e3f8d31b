"""vg3s's own dataset plugins (the ``vg3s.dataset`` entry points name these classes here; torch-free).

* ``synthetic`` (the default): the procedurally generated scenes, in the nuScenes + SurroundOcc layout;
* ``nuscenes``: nuScenes cameras + SurroundOcc labels (the paper's setting);
* ``occ3d_nuscenes``: nuScenes cameras + Occ3D labels, camera-mask mIoU and RayIoU;
* ``kitti360_sscbench``: SSCBench-KITTI-360, one camera.

Each is defined by its format, in ``vg3s.data.formats.<format>.config`` (:mod:`vg3s.data.formats`), and
re-exported here so the entry points and older imports keep resolving.
"""

from .formats.kitti360.config import Kitti360DataConfig
from .formats.nuscenes.config import NuScenesDataConfig, SyntheticDataConfig
from .formats.occ3d.config import Occ3DDataConfig

__all__ = ["NuScenesDataConfig", "SyntheticDataConfig", "Occ3DDataConfig", "Kitti360DataConfig"]
