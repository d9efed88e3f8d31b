"""The label specification of a dataset: what every label id means, and what loss, metrics and pictures read.

Each dataset plugin's config returns one :class:`LabelSpec` (``DataConfig.label_spec()``); nothing else in vg3s
knows a dataset's classes. The loss (class weights, ignored voxels), the metrics (which classes count for mIoU,
the empty label for SC IoU), the report tables and pictures (names, colours), the trivial baselines (the empty
label) and ``task=predict`` (the dataset's own file ids) all take it from the spec.

Model convention. The decoder predicts one semantic logit per label other than empty, and the splatting appends
the empty probability as the **last** channel, so inside vg3s the labels are ``0 .. num_labels - 1`` with empty
last (SurroundOcc's own convention: 0 noise, 1..16 classes, 17 empty; Occ3D's: 0..16, 17 free). A dataset
whose files use other ids (SSCBench-KITTI-360: 0 empty, 1..18 classes) maps them when it reads a file and names
the file ids in :attr:`LabelSpec.file_ids`, which ``predict`` writes back. Voxels labelled :attr:`ignore_label`
(a label id, or an id >= ``num_labels`` such as 255) are left out of losses and metrics, as are voxels outside a
sample's evaluation mask (``MultiViewBatch.mask``: Occ3D's camera mask).

This module is torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vg3s.contracts.labels import IGNORE_INDEX
from vg3s.errors import ContractError

__all__ = ["LabelSpec", "IGNORE_INDEX", "ABSENT_IOU"]

#: ``LabelSpec.absent_iou`` -> the IoU of a class absent from the ground truth (NaN: left out of the mean)
ABSENT_IOU = {"one": 1.0, "nan": float("nan"), "zero": 0.0}


@dataclass(frozen=True)
class LabelSpec:
    """One dataset's labels, in vg3s's convention (``0 .. num_labels - 1``, empty last).

    Attributes:
        name: the label set (``"nuscenes-surroundocc"``), shown in reports.
        class_names: one name per label id, the empty label's included (``"empty"`` / ``"free"``).
        colors: ``(R, G, B)`` display colour per label id.
        ignore_label: a label id (SurroundOcc's noise 0: predicted, but never scored) or :data:`IGNORE_INDEX`;
            voxels with it count in no loss and no metric.
        miou_labels: the label ids averaged into SSC mIoU (default: every id but empty and ``ignore_label``).
        ce_weights: CE class weight per label id, as the dataset's reference implementation sets them; ``None``
            for uniform weights.
        camera_names: the cameras of a sample, in the order of ``MultiViewBatch.images``' ``S`` axis.
        file_ids: the id each label has in the dataset's own files, if they differ (``predict`` writes those).
        extra_metrics: further metrics the dataset's benchmark reports (``("rayiou",)`` for Occ3D).
        short_names: column headers for tables (default: ``class_names``).
        absent_iou: the IoU of a scored class that never occurs in the evaluated ground truth, as the dataset's
            benchmark scores it (:data:`ABSENT_IOU`): ``"one"`` (GaussianFormer's ``MeanIoU``, the nuScenes /
            SurroundOcc setting), ``"nan"`` (left out of the mean: Occ3D's ``Metric_mIoU``), ``"zero"``
            (SSCBench's ``SSCMetrics``). Tables show such a class as "–" whatever the convention.
    """

    name: str
    class_names: tuple[str, ...]
    colors: tuple[tuple[int, int, int], ...]
    ignore_label: int = IGNORE_INDEX
    miou_labels: tuple[int, ...] | None = None
    ce_weights: tuple[float, ...] | None = None
    camera_names: tuple[str, ...] = ()
    file_ids: tuple[int, ...] | None = None
    extra_metrics: tuple[str, ...] = ()
    short_names: tuple[str, ...] | None = None
    absent_iou: str = "one"

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise ContractError(f"LabelSpec {self.name!r} is inconsistent: " + "; ".join(problems))

    def problems(self) -> list[str]:
        """Every inconsistency of the spec (empty when it is sound); ``check_dataset`` reports them."""
        n, p = len(self.class_names), []
        if n < 2:
            p.append(f"needs at least one class and the empty label, got {n} names")
        if len(set(self.class_names)) != n:
            p.append(f"class_names repeat a name: {list(self.class_names)}")
        if len(self.colors) != n or any(len(c) != 3 or not all(0 <= v <= 255 for v in c) for c in self.colors):
            p.append(f"colors: needs one (R, G, B) in 0..255 per label ({n}), got {len(self.colors)}")
        if not (0 <= self.ignore_label < n - 1 or self.ignore_label >= n):
            p.append(f"ignore_label {self.ignore_label} must be a class id (< {n - 1}) or an id >= {n}, never "
                     "the empty label")
        miou = self.miou_labels if self.miou_labels is not None else ()
        if any(not 0 <= c < n - 1 for c in miou) or len(set(miou)) != len(miou):
            p.append(f"miou_labels must be distinct class ids in 0..{n - 2} (not empty), got {list(miou)}")
        if self.ce_weights is not None and (len(self.ce_weights) != n or any(w <= 0 for w in self.ce_weights)):
            p.append(f"ce_weights: needs one positive weight per label ({n}), got {list(self.ce_weights)}")
        if self.file_ids is not None and (len(self.file_ids) != n or len(set(self.file_ids)) != n):
            p.append(f"file_ids: needs one distinct file id per label ({n}), got {list(self.file_ids)}")
        if self.short_names is not None and len(self.short_names) != n:
            p.append(f"short_names: needs one per label ({n}), got {len(self.short_names)}")
        if self.absent_iou not in ABSENT_IOU:
            p.append(f"absent_iou must be one of {sorted(ABSENT_IOU)}, got {self.absent_iou!r}")
        return p

    # ------------------------------------------------------------------ derived
    @property
    def num_labels(self) -> int:
        """Label ids ``0 .. num_labels - 1`` (the model's output channels)."""
        return len(self.class_names)

    @property
    def empty_label(self) -> int:
        """The empty / free label: always the last one (the splatting's empty channel)."""
        return self.num_labels - 1

    @property
    def num_logits(self) -> int:
        """Semantic logits per Gaussian: every label but empty."""
        return self.num_labels - 1

    @property
    def scored_labels(self) -> tuple[int, ...]:
        """The label ids averaged into mIoU."""
        if self.miou_labels is not None:
            return tuple(self.miou_labels)
        return tuple(c for c in range(self.empty_label) if c != self.ignore_label)

    @property
    def scored_names(self) -> tuple[str, ...]:
        return tuple(self.class_names[c] for c in self.scored_labels)

    @property
    def column_names(self) -> tuple[str, ...]:
        """Table headers of the scored classes."""
        names = self.short_names or self.class_names
        return tuple(names[c] for c in self.scored_labels)

    def palette(self) -> np.ndarray:
        """``[num_labels, 3]`` uint8 display colours indexed by label."""
        return np.asarray(self.colors, dtype=np.uint8)

    def label_of(self, name: str) -> int:
        """The label id of a class name."""
        try:
            return self.class_names.index(name)
        except ValueError:
            raise ContractError(f"{self.name}: unknown class {name!r}; classes are "
                                f"{', '.join(self.class_names)}") from None

    def to_file_ids(self, labels: np.ndarray) -> np.ndarray:
        """Labels in the dataset's own file ids (:attr:`file_ids`); ignored voxels keep :attr:`ignore_label`."""
        if self.file_ids is None:
            return labels
        lut = np.full(max(IGNORE_INDEX, self.ignore_label) + 1, self.ignore_label, dtype=np.int64)
        lut[: self.num_labels] = self.file_ids
        return lut[labels]

    def file_lut(self) -> np.ndarray | None:
        """``[max file id + 1]`` file id -> label (unknown ids -> :attr:`ignore_label`), or ``None`` if identical."""
        if self.file_ids is None:
            return None
        lut = np.full(max(max(self.file_ids), IGNORE_INDEX) + 1, self.ignore_label, dtype=np.uint8)
        lut[list(self.file_ids)] = np.arange(self.num_labels)
        return lut

