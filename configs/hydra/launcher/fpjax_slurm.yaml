# @package _global_
# Hydra's submitit launcher on SLURM: one job per multirun point, one JAX process per job, one
# GPU each (set partition/account for your cluster):
#   fpjax-sweep study=mc_table2 hydra/launcher=fpjax_slurm hydra.launcher.partition=gpu \
#     -m controller=pi,fsa,lechappe,du,proposed
#   fpjax-report multirun/sweep/mc_table2          # aggregate every job into one report
# Each job sees its GPU alone, so it may take most of its memory; preallocation stays off so a
# job's footprint is what it uses. Multi-host runs of one very large sweep (one job over several
# nodes) call jax.distributed.initialize() first: see benchmarks/RESULTS.md, "Multi-node".
defaults:
  - submitit_slurm@hydra.launcher
hydra:
  launcher:
    timeout_min: 240
    nodes: 1
    tasks_per_node: 1      # one JAX process per job
    gpus_per_node: 1
    cpus_per_task: 8
    mem_gb: 32
    setup:                 # run in the sbatch script before Python starts
      - export XLA_PYTHON_CLIENT_PREALLOCATE=false
      - export XLA_PYTHON_CLIENT_MEM_FRACTION=0.9
  job:
    env_set:
      XLA_PYTHON_CLIENT_PREALLOCATE: "false"
      XLA_PYTHON_CLIENT_MEM_FRACTION: "0.9"
