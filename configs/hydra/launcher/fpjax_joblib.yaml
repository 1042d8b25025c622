# @package _global_
# Hydra's joblib launcher (local processes), one JAX process per job:
#   fpjax-sweep study=mismatch hydra/launcher=fpjax_joblib -m controller=lechappe,du,proposed
#   fpjax-sweep study=mc_table2 hydra/launcher=fpjax_joblib -m sweep.part=0/4,1/4,2/4,3/4  (one sweep, 4 parts)
# joblib's default loky backend starts each worker with fork+exec (loky's "loky" start method):
# a fresh interpreter, like multiprocessing's "spawn", so no worker inherits the parent's JAX
# runtime or threads (forking a process that runs XLA is unsafe). Jobs share the machine: give
# each at most its share of a GPU's memory and do not preallocate.
defaults:
  - joblib@hydra.launcher
hydra:
  launcher:
    n_jobs: 2              # concurrent jobs (processes); -1 = one per core
    backend: loky          # process-based, fork+exec (spawn-equivalent); never "multiprocessing"
    prefer: processes
  job:
    env_set:
      XLA_PYTHON_CLIENT_PREALLOCATE: "false"
      XLA_PYTHON_CLIENT_MEM_FRACTION: "0.45"   # about 1/n_jobs of one accelerator, with headroom
      # CPU: the concurrency-optimised scheduler of XLA CPU can deadlock on large batched
      # closed loops (measured: proposed/du at >= 4000 scenarios per call); each job's share
      # of the host devices (cores / n_jobs; of a flag given twice XLA takes the last)
      XLA_FLAGS: ${oc.env:XLA_FLAGS,""} --xla_force_host_platform_device_count=${fpjax_cores_per_job:${hydra.launcher.n_jobs}} --xla_cpu_enable_concurrency_optimized_scheduler=false
