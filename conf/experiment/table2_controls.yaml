# @package _global_
# Table 2 with its controls: the six rows of the paper, the label-supervised 2D control (dinov2_sup2d_hgfa) and
# random-init controls of the 3D (vggt_random_hgfa) and the 2D (dinov2_random_hgfa) architectures, so a row's
# gain can be told apart from what the architecture gets with no pretraining at all.
#   python -m vg3s --multirun +experiment=table2_controls seeds=3 +launcher=joblib
defaults:
  - table2
hydra:
  sweeper:
    params:
      pipeline: gaussianformer2,dinov2_hgfa,vggt_hgfa,dggt_hgfa,dinov3_hgfa,dvgt_hgfa,dinov2_sup2d_hgfa,vggt_random_hgfa,dinov2_random_hgfa
