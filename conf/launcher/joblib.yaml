# @package _global_
# Local parallel jobs. Needs `pip install vg3s[joblib]`. Each job gets its own process; on a
# small machine keep n_jobs x torch threads <= cores (e.g. OMP_NUM_THREADS=1 with n_jobs=2).
defaults:
  - override /hydra/launcher: joblib
hydra:
  launcher:
    n_jobs: 2
    prefer: processes
