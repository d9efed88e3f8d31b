# @package _global_
# SLURM job arrays through submitit. Needs `pip install vg3s[slurm]` on the login node and the
# compute nodes (same environment). One GPU per job; adapt partition / account to your cluster:
#   python -m vg3s --multirun +experiment=table2 scale=paper +launcher=slurm \
#       hydra.launcher.partition=gpu hydra.launcher.account=myproj
defaults:
  - override /hydra/launcher: submitit_slurm
hydra:
  launcher:
    timeout_min: 2880
    nodes: 1
    tasks_per_node: 1
    gpus_per_node: 1
    cpus_per_task: 8
    mem_gb: 64
    array_parallelism: 16
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
