"""Training objectives of GAGeo: the official criterion (``GAGeoCriterion``), its Hungarian matcher and
the stateless loss terms (``gageo.losses.functional``)."""

from gageo.losses.criterion import METRIC_KEYS, TERMS, GAGeoCriterion
from gageo.losses.functional import rotation_geodesic_angle
from gageo.losses.matcher import HungarianMatcher

__all__ = ["GAGeoCriterion", "HungarianMatcher", "METRIC_KEYS", "TERMS", "rotation_geodesic_angle"]
