"""GAGeo prediction heads: box, SAM-style mask, position heatmap, π³ camera, MoCo contrastive."""

from gageo.models.heads.box import BoxHead
from gageo.models.heads.camera import Pi3CameraHead, rotation_to_euler_zyx, svd_orthogonalize
from gageo.models.heads.contrastive import ContrastiveHead, masked_average_pool
from gageo.models.heads.heatmap import HeatmapHead
from gageo.models.heads.mask import MaskHead

__all__ = [
    "BoxHead",
    "MaskHead",
    "HeatmapHead",
    "Pi3CameraHead",
    "ContrastiveHead",
    "masked_average_pool",
    "svd_orthogonalize",
    "rotation_to_euler_zyx",
]
