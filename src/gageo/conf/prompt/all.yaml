# @package data
# Training prompt type (official): one type per batch, drawn uniformly from point / box / mask.
fixed_prompt_type: null
