# @package _global_
# Hydra's submitit launcher, local executor: each job is its own Python process started by
# submitit (as on a cluster, without SLURM); used by the tests and for dry runs of SLURM sweeps:
#   fpjax-sweep study=mismatch hydra/launcher=fpjax_submitit_local -m controller=lechappe,du,proposed
#   fpjax-sweep study=mc_table2 hydra/launcher=fpjax_submitit_local -m sweep.part=0/4,1/4,2/4,3/4  (one sweep, 4 parts)
defaults:
  - submitit_local@hydra.launcher
hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 1
    tasks_per_node: 1      # one JAX process per job
    nodes: 1
    gpus_per_node: 0
  job:
    env_set:
      XLA_PYTHON_CLIENT_PREALLOCATE: "false"
      XLA_PYTHON_CLIENT_MEM_FRACTION: "0.45"
      # one host device per core of the task (of a flag given twice XLA takes the last)
      XLA_FLAGS: ${oc.env:XLA_FLAGS,""} --xla_force_host_platform_device_count=${hydra.launcher.cpus_per_task} --xla_cpu_enable_concurrency_optimized_scheduler=false
