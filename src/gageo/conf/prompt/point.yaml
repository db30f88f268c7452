# @package data
# Training prompt type: every training batch uses the point prompt.
fixed_prompt_type: point
