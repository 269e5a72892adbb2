# Relative paths are relative to where the command is started (hydra.job.chdir is false).
root_dir: ${hydra:runtime.cwd}
data_dir: ${paths.root_dir}/data
log_dir: outputs
output_dir: ${hydra:runtime.output_dir}   # this job's folder (one per multirun job)
