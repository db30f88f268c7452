# @package model.net
# Number of object task tokens (box / mask queries) in the reference stream.
settings:
  num_object_tokens: 1
