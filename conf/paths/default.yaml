root_dir: ${oc.env:BUOL_ROOT,.}
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/outputs
cache_dir: ${paths.root_dir}/cache
output_dir: ${hydra:runtime.output_dir}
