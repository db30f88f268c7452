# @package data
# Training prompt type: every training batch uses the box prompt.
fixed_prompt_type: box
