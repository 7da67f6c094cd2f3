"""Pull-push fill (Gortler et al. 1996, "The Lumigraph"): every texel of a map gets the
colour of the valid texels around it, smoothly, in O(texels).

Pull: a pyramid of 2 x 2 sums of (colour x weight, weight), weight 1 on valid texels and 0
elsewhere, down to one texel. Push: from the coarsest level up, a texel whose block holds some
valid texel takes the block's average; one whose block holds none takes the bilinear
upsampling of the coarser level. The weights are counts, so averages of one colour are that
colour to the last bit when its multiples are exact (dyadic colours; otherwise to rounding).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["pull_push"]


def pull_push(tex: Tensor, valid: Tensor) -> Tensor:
    """Fill the texels of ``tex`` that are not ``valid`` from the valid ones.

    Args:
        tex: [H,W,C] map (any float dtype, any values; invalid texels may hold anything
            finite).
        valid: [H,W] bool, the texels to keep and fill from.

    Returns:
        [H,W,C]: ``tex`` where ``valid`` (bit for bit), the pull-push fill elsewhere. Where no
        texel at all is valid there is nothing to fill from, and ``tex`` comes back as it is
        (decided on the device: no host sync).
    """
    h, w, c = tex.shape
    weight = valid.to(tex.dtype)[None, None]  # [1,1,H,W]
    level = torch.cat([tex.permute(2, 0, 1)[None] * weight, weight], dim=1)  # [1,C+1,H,W]
    pyramid = []
    while level.shape[2] > 1 or level.shape[3] > 1:
        # 2 x 2 sums; a partial block at an odd edge sums what it has (weight counts it).
        level = F.avg_pool2d(level, 2, 2, ceil_mode=True, divisor_override=1)
        pyramid.append(level)
    filled = None
    for level in reversed(pyramid):
        sums, count = level[:, :c], level[:, c:]
        own = sums / count.clamp_min(1.0)  # counts are whole numbers: an exact average
        if filled is not None:
            own = torch.where(count > 0, own, _up(filled, *level.shape[2:]))
        filled = own
    if filled is None:  # a 1 x 1 map: nothing to fill from but itself
        return tex
    total = pyramid[-1][0, c]  # [1,1]: how many texels are valid
    out = _up(filled, h, w)[0].permute(1, 2, 0)
    # Level 0 needs no average: its valid texels are the map itself.
    return torch.where(valid[..., None] | (total == 0), tex, out)


def _up(x: Tensor, h: int, w: int) -> Tensor:
    """[1,C,h',w'] -> [1,C,h,w] for h <= 2 h', w <= 2 w': bilinear at twice the size (texel
    centres of the coarse level at the fine level's 2 i + 0.5), cropped."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)[:, :, :h, :w]
