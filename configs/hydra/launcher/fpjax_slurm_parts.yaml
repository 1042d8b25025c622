# @package _global_
# One sweep split over a SLURM job array through Hydra's submitit launcher: the multirun over
# sweep.part makes one array task per part; every part writes into the same directory (on a
# filesystem shared by the nodes, with working file locks: NFS with its lock service, Lustre
# mounted with flock), and the part that finishes last assembles the study:
#   fpjax-sweep study=mc_table2 sweep.samples=1000000 hydra/launcher=fpjax_slurm_parts \
#     hydra.launcher.partition=cpu -m sweep.part=$(seq -s, -f %g/64 0 63)
#   fpjax-report multirun/sweep/mc_table2          # the assembled study's report (again)
# A part killed (time limit, preemption) loses at most the chunk it was computing: submit the
# same command again; verified chunks are kept, the missing ones computed. Idle parts take
# chunks left by others (sweep.steal=true), so the array may run fewer tasks at once than parts.
defaults:
  - submitit_slurm@hydra.launcher
hydra:
  launcher:
    timeout_min: 240
    nodes: 1
    tasks_per_node: 1      # one JAX process per part
    cpus_per_task: 16      # one XLA CPU device per core of the task (XLA_FLAGS below)
    gpus_per_node: 0       # CPU nodes; for GPU parts set 1 and XLA_PYTHON_CLIENT_MEM_FRACTION
    mem_gb: 16
    array_parallelism: 64  # array tasks running at once (sbatch --array=0-N%64)
    setup:                 # run in the sbatch script before Python starts
      - export XLA_PYTHON_CLIENT_PREALLOCATE=false
  job:
    env_set:
      XLA_PYTHON_CLIENT_PREALLOCATE: "false"
      XLA_PYTHON_CLIENT_MEM_FRACTION: "0.9"
      # the caller's flags, then the task's cores, not the login node's (fpjax-sweep's own
      # count happens where it is launched; of a flag given twice XLA takes the last); see
      # fpjax_joblib.yaml for the scheduler flag
      XLA_FLAGS: ${oc.env:XLA_FLAGS,""} --xla_force_host_platform_device_count=${hydra.launcher.cpus_per_task} --xla_cpu_enable_concurrency_optimized_scheduler=false
