# @package _global_
# Mini-study (docs/pretraining.md): at demo scale, does a geometry-grounded VFM help occupancy more than a
# semantic-only one? hgfa on a random-init vggt (control), the geometry-pretrained vggt and the
# semantic-only dinov2 shipped in vg3s/weights, and the trainable ResNet + FPN baseline; 3 seeds each.
#   python -m vg3s --multirun +experiment=ministudy
#   python -m vg3s report multirun/<date>/<time>      # mean +- spread per row, beside the paper's Table 2
# Rows are keyed by the pipeline: gaussianformer2, vggt_random_hgfa, dinov2_hgfa, vggt_hgfa.
defaults:
  - /pipeline: vggt_hgfa
# Each job trains the full demo schedule (96 training samples x 5 epochs = 480 steps, the demo preset's); the
# recorded study (benchmarks/RESULTS.md) ran the 12 jobs in ~50 min on 2 AMD EPYC cores with +launcher=joblib
# and OMP_NUM_THREADS=1. The earlier, shorter study: data.synthetic.num_train=48 train.epochs=4 (192 steps).
report:
  table: ministudy
  row: ${hydra:runtime.choices.pipeline}
hydra:
  sweeper:
    params:
      pipeline: gaussianformer2,vggt_random_hgfa,dinov2_hgfa,vggt_hgfa
      seed: 0,1,2
