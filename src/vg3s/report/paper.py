"""The paper's tables: their rows in paper order and the numbers the paper reports.

Every sweep preset in ``conf/experiment/`` names one of these tables (``report.table``) and
gives each job a row key (``report.row``); :mod:`vg3s.report.tables` lays the measured metrics
out in this order next to the paper's numbers. Numbers are nuScenes val (SurroundOcc labels),
from the VG3S paper's Tables 1-5.
"""

from __future__ import annotations

from dataclasses import dataclass

from vg3s.data.nuscenes import SURROUNDOCC_LABELS

__all__ = ["PaperRow", "PaperTable", "TABLES", "get_table"]


@dataclass(frozen=True)
class PaperRow:
    """One row: the key jobs report (``report.row``), its label in the paper, the reported numbers."""

    key: str
    label: str
    iou: float | None
    miou: float | None
    per_class: tuple[float, ...] | None = None


@dataclass(frozen=True)
class PaperTable:
    """A table of the paper; every one is on nuScenes with SurroundOcc labels (``dataset``).

    ``reference``: the key of the row the others are compared with (difference, 95 % CI, Welch's t-test), the
    row each table asks its question against (Table 2: the ResNet-101 baseline, Tables 3 and 4: the full HGFA,
    Table 5: K = 4); ``None`` for a table of one row.
    """

    name: str
    title: str
    rows: tuple[PaperRow, ...]
    per_class: bool = False
    dataset: str = "nuscenes"
    reference: str | None = None

    def row(self, key: str) -> PaperRow | None:
        return next((r for r in self.rows if r.key == key), None)


_GF2_CLASSES = (20.15, 12.99, 27.61, 30.23, 11.19, 15.31, 12.64, 9.63, 13.31, 22.26, 39.68, 23.47, 25.62, 23.20,
                12.25, 20.73)
_VG3S_CLASSES = (20.78, 12.40, 28.09, 29.53, 11.93, 15.59, 12.38, 10.61, 14.65, 21.74, 42.42, 26.39, 28.06, 26.58,
                 17.46, 25.76)
assert len(_GF2_CLASSES) == len(_VG3S_CLASSES) == len(SURROUNDOCC_LABELS.scored_labels)

_BASE = PaperRow("hgfa", "VG3S-base", 33.29, 21.10)

TABLES: dict[str, PaperTable] = {t.name: t for t in (
    PaperTable("table1", "Table 1: 3D semantic occupancy on nuScenes (VG3S = DVGT + HGFA)", (
        PaperRow("dvgt", "VG3S (Ours)", 34.41, 21.52, _VG3S_CLASSES),
    ), per_class=True),
    PaperTable("table2", "Table 2: generalization across VFMs (all with HGFA)", (
        PaperRow("resnet101", "GaussianFormer-2", 30.56, 20.02),
        PaperRow("dinov2", "VG3S-DINOv2", 32.34, 20.42),
        PaperRow("vggt", "VG3S-VGGT", 33.29, 21.10),
        PaperRow("dggt", "VG3S-DGGT", 33.37, 20.81),
        PaperRow("dinov3", "VG3S-DINOv3", 33.20, 21.36),
        PaperRow("dvgt", "VG3S-DVGT", 34.41, 21.52),
    ), reference="resnet101"),
    PaperTable("table3", "Table 3: effect of the HGFA (VGGT)", (
        _BASE,
        PaperRow("dpt", "w/o HGFA", 30.59, 19.31),
    ), reference="hgfa"),
    PaperTable("table4", "Table 4: components of the HGFA (VGGT)", (
        _BASE,
        PaperRow("hgfa_no_gatf", "w/o GATF", 32.52, 20.43),
        PaperRow("hgfa_no_tatr", "w/o TATR", 32.70, 20.38),
        PaperRow("hgfa_no_lsfp", "w/o LSFP", 32.57, 20.33),
    ), reference="hgfa"),
    PaperTable("table5", "Table 5: number of groups K in the GATF (VGGT)", (
        PaperRow("K=1", "K = 1", 31.45, 19.52),
        PaperRow("K=3", "K = 3", 32.66, 20.25),
        PaperRow("K=4", "K = 4", 33.29, 21.10),
        PaperRow("K=6", "K = 6", 32.57, 20.55),
    ), reference="K=4"),
    PaperTable("ministudy", "Mini-study: pretrained demo VFMs (demo scale; paper numbers = Table 2, nuScenes)", (
        PaperRow("gaussianformer2", "GaussianFormer-2 (trainable ResNet + FPN)", 30.56, 20.02),
        PaperRow("vggt_random_hgfa", "VG3S-VGGT, random init (control)", None, None),
        PaperRow("dinov2_hgfa", "VG3S-DINOv2, semantic-only pretrained", 32.34, 20.42),
        PaperRow("vggt_hgfa", "VG3S-VGGT, geometry pretrained", 33.29, 21.10),
    ), reference="gaussianformer2"),
)}


def get_table(name: str) -> PaperTable:
    if name not in TABLES:
        raise KeyError(f"unknown paper table {name!r}; known: {', '.join(TABLES)}")
    return TABLES[name]
