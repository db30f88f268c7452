# @package data.presence
# Every training tile shows its target (the paper's recipe; scale=paper pins it): objectness is never taught
# to say "not here".
kind: "off"
rate: 0.0
