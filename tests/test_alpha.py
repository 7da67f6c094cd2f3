"""clipmesh.io.alpha: which alpha mode a map asks for, the mask's rule, and when back faces
are needed."""

import numpy as np
import pytest

from clipmesh.geometry import grid, icosphere
from clipmesh.io.alpha import AlphaMode, alpha_mode, binarize_alpha, double_sided


def test_a_map_opaque_everywhere_is_opaque_even_when_blend_is_kept():
    alpha = np.full((4, 5), 0.995)
    assert alpha_mode(alpha) == AlphaMode("OPAQUE")
    assert alpha_mode(alpha, keep_blend=True) == AlphaMode("OPAQUE")


def test_a_map_with_any_transparency_is_a_mask_or_blended_when_asked():
    alpha = np.ones((4, 5))
    alpha[2, 3] = 0.99  # not above 0.99: one texel is enough
    assert alpha_mode(alpha) == AlphaMode("MASK", 0.5)
    assert alpha_mode(alpha, cutoff=0.3) == AlphaMode("MASK", 0.3)
    assert alpha_mode(alpha, keep_blend=True) == AlphaMode("BLEND")


@pytest.mark.parametrize(
    ("alpha", "options", "message"),
    [
        (np.zeros((0, 3)), {}, "non-empty"),
        (np.array([[0.5, np.nan]]), {}, "finite"),
        (np.ones((2, 2)), {"cutoff": 0.0}, r"cutoff must be in \(0, 1\]"),
        (np.ones((2, 2)), {"cutoff": 1.5}, r"cutoff must be in \(0, 1\]"),
    ],
)
def test_bad_alpha_or_cutoff_is_refused(alpha, options, message):
    with pytest.raises(ValueError, match=message):
        alpha_mode(alpha, **options)


def test_a_mode_holds_a_cutoff_exactly_when_it_is_a_mask():
    with pytest.raises(ValueError, match="only MASK has a cutoff"):
        AlphaMode("BLEND", 0.5)
    with pytest.raises(ValueError, match="cutoff"):
        AlphaMode("MASK")
    with pytest.raises(ValueError, match="OPAQUE, MASK or BLEND"):
        AlphaMode("CLIP", 0.5)


def test_binarizing_keeps_what_reaches_the_cutoff():
    # glTF's rule: alpha >= cutoff is drawn, below is not.
    alpha = np.array([0.0, 0.49, 0.5, 0.51, 1.0])
    assert binarize_alpha(alpha, 0.5).tolist() == [0.0, 0.0, 1.0, 1.0, 1.0]


def test_only_an_opaque_closed_mesh_is_single_sided():
    closed, open_grid = icosphere(1).faces, grid(3, 2).faces
    assert not double_sided(AlphaMode("OPAQUE"), closed)
    assert double_sided(AlphaMode("OPAQUE"), open_grid)  # its back shows past the border
    assert double_sided(AlphaMode("MASK", 0.5), closed)  # and through what the mask cuts
    assert double_sided(AlphaMode("BLEND"), closed)
