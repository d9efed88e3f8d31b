"""The settings of DINOv2's and DINOv3's self-supervised recipes, scaled for a CPU (the sources and the scaling:
:mod:`vg3s.vfm.pretrain.ssl`)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SSLRecipe", "DINOV2_RECIPE", "DINOV3_RECIPE"]


@dataclass(frozen=True)
class SSLRecipe:
    """The settings of one family's self-supervised recipe (official values unless noted "CPU")."""

    global_patches: int = 8  # CPU; official 224 px = 16 patches at patch 14
    local_patches: int = 4  # CPU; official 98 px = 7 patches
    local_crops: int = 8
    global_scale: tuple[float, float] = (0.32, 1.0)
    local_scale: tuple[float, float] = (0.05, 0.32)
    head_hidden: int = 512  # CPU; official 2048
    head_bottleneck: int = 128  # CPU; official 256
    prototypes: int = 2048  # CPU; official 65536
    student_temp: float = 0.1
    teacher_temp: tuple[float, float] = (0.04, 0.07)
    teacher_temp_warmup: float = 0.3  # fraction of the run (DINOv2: 30 of 100 epochs)
    momentum: tuple[float, float] = (0.992, 1.0)  # cosine from the first to the second value
    sinkhorn: bool = False  # else softmax centring
    separate_ibot_head: bool = False
    weight_norm_last: bool = True
    mask_probability: float = 0.5
    mask_ratio: tuple[float, float] = (0.1, 0.5)
    mask_upper_edge: bool = False  # DINOv3: mask int(N * upper edge) patches, topped up to the exact count
    koleo_weight: float = 0.1
    ibot_weight: float = 1.0
    freeze_last_layer: float = 0.01  # fraction of the run
    gram_weight: float = 0.0
    gram_start: float = 0.5  # fraction of the run at which the Gram teacher is taken (CPU; official ~1M iterations)
    gram_momentum: float = 0.999
    gram_upscale: int = 2  # Gram teacher crops at this multiple of the student's global size


DINOV2_RECIPE = SSLRecipe()
#: DINOv3: Sinkhorn-Knopp, separate iBOT head, plain last layer, upper-edge mask ratios, constant momentum
#: 0.994, teacher temperature warm-up over 10 % (100 of 1000 epochs), Gram anchoring with weight 2
DINOV3_RECIPE = SSLRecipe(sinkhorn=True, separate_ibot_head=True, weight_norm_last=False, mask_upper_edge=True,
                          momentum=(0.994, 0.994), teacher_temp_warmup=0.1, gram_weight=2.0)
