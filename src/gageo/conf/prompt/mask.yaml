# @package data
# Training prompt type: every training batch uses the mask prompt.
fixed_prompt_type: mask
