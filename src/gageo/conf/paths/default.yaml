# Where things live. Runs never chdir; everything a run writes goes under ${paths.output_dir}.
# GAGEO_DATA_DIR moves generated / downloaded datasets elsewhere.
root_dir: ${hydra:runtime.cwd}
data_dir: ${oc.env:GAGEO_DATA_DIR,${paths.root_dir}/data}
log_dir: ${paths.root_dir}/outputs
output_dir: ${hydra:runtime.output_dir}
