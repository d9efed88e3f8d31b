"""Public contracts between the pieces of a vg3s pipeline.

Every plugin talks to the rest of vg3s through the types in this module and
nothing else, so a third-party VFM or adapter only needs to honour them:

    images [B, T, S, 3, H, W] --VFM--> VFMTokens --adapter--> FeaturePyramid
        --decoder--> GaussianSet --splatting--> occupancy [B, X, Y, Z, K]

Shape letters used throughout the package:

* ``B`` batch, ``T`` frames (the last one is the current frame), ``S`` cameras;
* ``N`` VFM layers, ``L_j = h_j * w_j`` patch tokens of layer ``j``, ``D_j`` its width;
* ``K`` pyramid levels, ``D`` the decoder width, ``J`` Gaussians, ``C`` semantic logits.

Labels are the dataset's (:class:`vg3s.data.labels.LabelSpec`): ``K`` label ids, empty last, 255 = ignored.

Import the names from here (``from vg3s.interfaces import VFM``): this module re-exports them from the
small modules of :mod:`vg3s.contracts` that define them, and imports only ``torch`` (and the torch-free
:mod:`vg3s.errors` and :mod:`vg3s.system`) so that plugin packages can depend on it cheaply.
"""

from vg3s.contracts.adapter import Adapter
from vg3s.contracts.batch import MultiViewBatch
from vg3s.contracts.decoder import GaussianSet, VoxelGrid
from vg3s.contracts.tokens import FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens
from vg3s.contracts.vfm import VFM
from vg3s.errors import ContractError

__all__ = [
    "MultiViewBatch",
    "VFMSpec",
    "VFMTokens",
    "FeaturePyramid",
    "PyramidSpec",
    "GaussianSet",
    "VFM",
    "Adapter",
    "ContractError",
    "VoxelGrid",
]
