"""Re-exports of the synthetic world's nuScenes-layout writer and cache (:mod:`vg3s.data.formats.nuscenes.writer`),
for older imports."""

from .formats.nuscenes.writer import (
    GENERATOR_VERSION,
    SplitSpec,
    cache_key,
    ensure_synthetic,
    generate_dataset,
    generate_split,
    render_frame,
    scene_seed,
)

__all__ = ["GENERATOR_VERSION", "SplitSpec", "generate_split", "generate_dataset", "ensure_synthetic",
           "cache_key", "scene_seed", "render_frame"]
