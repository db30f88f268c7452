# @package data.presence
# A departure from the paper (docs/search.md, "Presence from target-free tiles"): with probability `rate` a
# training sample's satellite window is replaced by a window of the same city that does not meet the target
# building's footprint (gageo.data.presence); only the objectness term trains on it, with all-zero labels,
# so that the box head's objectness (what area search ranks windows by) learns to say "not here".
# Validation and test tiles are unchanged. Needs SynthCity's meta/ geometry (refused on real CMA-Loc).
kind: target_free_tiles
# one sample in four: three positives in four keep most of the box / mask / pose supervision per step (the
# in-tile metrics must stay within 2 Acc@50 points), while each batch of 8 holds two negatives on average,
# enough for the focal objectness term to see both labels in nearly every step (P(no negative) = 0.75^8 = 10 %)
rate: 0.25
# a window must stay this many satellite pixels clear of the footprint (anti-aliased roof edges)
margin_px: 2.0
