"""GAGeo prediction heads: box, SAM-style mask, position heatmap, π³ camera, MoCo contrastive, and the
per-layer box / mask heads of deep supervision."""

from gageo.models.heads.box import BoxHead
from gageo.models.heads.camera import Pi3CameraHead, rotation_to_euler_zyx, svd_orthogonalize
from gageo.models.heads.contrastive import ContrastiveHead, masked_average_pool
from gageo.models.heads.heatmap import HeatmapHead
from gageo.models.heads.intermediate import IntermediateHeads
from gageo.models.heads.mask import MaskHead

__all__ = [
    "BoxHead",
    "MaskHead",
    "HeatmapHead",
    "Pi3CameraHead",
    "ContrastiveHead",
    "IntermediateHeads",
    "masked_average_pool",
    "svd_orthogonalize",
    "rotation_to_euler_zyx",
]
