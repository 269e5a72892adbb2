# SLURM scale-out through submitit: one array task per job.
#   python generate.py -m hydra/launcher=slurm dataset.num_jobs=64 'dataset.job=range(0,64)' +dataset=paper out_dir=/shared/sparq
defaults:
  - submitit_slurm
timeout_min: 240
cpus_per_task: 1
mem_gb: 4
nodes: 1
tasks_per_node: 1
array_parallelism: 256
partition: null
