"""The images CLIP sees in the paper run against a simulation of the reference's.

The reference (NasirKhalid24/CLIP-Mesh at e588c12, ``utils/camera.py``) is simulated here from
its formulas, written out independently of our code: its camera distribution and integer
projection (``CameraBatch.__getitem__``, ``persp_proj``), its repositioning
(``glm.translate`` by ``U(-dist_min // 2, dist_min // 2)`` along x and up) and its
backgrounds (``get_random_bg``: torchvision's ``GaussianBlur`` and resize_right's default
cubic resize, the latter written out below as its definition reads). Our paper preset's
views (``lens="reference"``, ``background_style="reference"``) are compared with it by
distribution: where the object lies in the image and how large it is, within 5 %; the
backgrounds' mean, contrast and spatial spectrum per kind, within 10 %.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchvision.transforms import GaussianBlur

from clipmesh.optim import Config
from clipmesh.optim.loop import training_cameras
from clipmesh.render import random_backgrounds

VIEWS = 20000


# ----------------------------------------------------------------------------------------------
# Views
# ----------------------------------------------------------------------------------------------


def reference_views(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The reference's paper views of its unit-size object (centre at the origin before the
    move): the object centre's max(|x|, |y|) NDC offset [n] and the image-space size of one
    unit at the centre's depth [n] (its focal length over that depth, in NDC units)."""
    rng = np.random.default_rng(seed)
    elev = np.radians(rng.beta(1.0, 5.0, n) * 90.0)
    azim = np.radians(rng.uniform(0.0, 360.0 + 1.0, n))
    dist = rng.uniform(5.0, 12.0, n)
    fov = rng.uniform(30.0, 90.0, n)
    # persp_proj: 2 near / (max_x - min_x) = 1 / tan(fov / 2) stored in an integer array.
    focal = np.trunc(1.0 / np.tan(np.radians(fov) / 2))
    eye = np.stack(
        [
            dist * np.cos(elev) * np.cos(azim),
            dist * np.sin(elev),
            dist * np.cos(elev) * np.sin(azim),
        ],
        axis=1,
    )
    limit = 5.0 // 2
    move = np.stack([rng.uniform(-limit, limit, n), rng.uniform(-limit, limit, n), np.zeros(n)], 1)
    # glm.lookAt(eye, 0, up = -y), right-handed: rows s, u, -f.
    forward = -eye / np.linalg.norm(eye, axis=1, keepdims=True)
    side = np.cross(forward, np.array([0.0, -1.0, 0.0]))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    up = np.cross(side, forward)
    rel = move - eye  # the moved centre, relative to the eye
    x, y, depth = (rel * side).sum(1), (rel * up).sum(1), (rel * forward).sum(1)
    offset = np.maximum(np.abs(focal * x / depth), np.abs(focal * y / depth))
    return offset, focal / depth


def our_views(config: Config, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The same two measures for our training views of a unit bounding sphere at the origin."""
    cameras, _ = training_cameras(config, n, torch.Generator().manual_seed(seed), np.zeros(3), 1.0)
    cameras = cameras.to(dtype=torch.float64)
    centre = cameras.clip_matrix[:, :, 3]  # the origin, homogeneous clip coordinates
    offset = (centre[:, :2] / centre[:, 3:]).abs().max(dim=1).values
    focal = 1.0 / torch.tan(torch.deg2rad(cameras.fov_deg) / 2)
    return offset.numpy(), (focal / centre[:, 3]).numpy()


@pytest.fixture(scope="module")
def views() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        "reference": reference_views(VIEWS, seed=0),
        "paper": our_views(Config(), VIEWS, seed=0),
        "exact": our_views(Config(lens="exact"), VIEWS, seed=0),
    }


QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)


@pytest.mark.parametrize("measure", ["offset", "size"])
def test_the_paper_views_place_and_size_the_object_as_the_references(views, measure):
    index = ("offset", "size").index(measure)
    reference, ours = views["reference"][index], views["paper"][index]
    assert ours.mean() == pytest.approx(reference.mean(), rel=0.05)
    for q in QUANTILES:
        assert np.quantile(ours, q) == pytest.approx(np.quantile(reference, q), rel=0.05), q


def test_the_reference_lens_is_what_makes_the_objects_smaller(views):
    """The reference's integer focal length: about 61 / 27 / 11 % of views at 1, 2, 3, so its
    objects are about a fifth smaller than the exact lens's; our exact lens differs from it by
    more than the 5 % the test above allows, so that test tells the two apart."""
    reference, exact = views["reference"][1].mean(), views["exact"][1].mean()
    assert exact / reference > 1.2


def test_the_ablation_switch_keeps_the_object_centred():
    offset, _ = our_views(Config(reposition=False), 100, seed=1)
    assert offset.max() < 1e-5


# ----------------------------------------------------------------------------------------------
# Backgrounds
# ----------------------------------------------------------------------------------------------

SIZE, PER_KIND = 96, 600
BLURS = [GaussianBlur(11, sigma=(5, 5)), GaussianBlur(11, sigma=(2, 2))]
BLURS += [GaussianBlur(5, sigma=(5, 5)), GaussianBlur(5, sigma=(2, 2))]


def keys_cubic(x: np.ndarray) -> np.ndarray:
    """resize_right's ``cubic``: Keys' kernel with a = -0.5."""
    x = np.abs(x)
    near = (1.5 * x**3 - 2.5 * x**2 + 1.0) * (x <= 1.0)
    far = (-0.5 * x**3 + 2.5 * x**2 - 4.0 * x + 2.0) * ((x > 1.0) & (x <= 2.0))
    return near + far


def cubic_resize_matrix(cells: int, size: int) -> np.ndarray:
    """[size, cells]: resize_right upsampling one axis by its defaults, pixel by pixel: the
    output pixel o looks at the input at (o + 0.5) * cells / size - 0.5, weighs the four
    input pixels around it by the cubic, normalizes the weights to sum to one, and reads the
    input as zero outside it (``pad_mode='constant'``)."""
    x = (np.arange(size) + 0.5) * cells / size - 0.5
    taps = np.floor(x)[:, None] - 1 + np.arange(4)  # [size, 4] the input pixels read
    weights = keys_cubic(x[:, None] - taps)
    weights /= weights.sum(axis=1, keepdims=True)
    matrix = np.zeros((size, cells))
    inside = (taps >= 0) & (taps < cells)
    rows = np.broadcast_to(np.arange(size)[:, None], taps.shape)
    np.add.at(matrix, (rows[inside], taps[inside].astype(int)), weights[inside])
    return matrix


def reference_backgrounds(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """n of ``get_random_bg``'s backgrounds of one kind, [n, SIZE, SIZE, 3]: each drawn as
    it draws one, the views that drew the same blur blurred together."""
    blur = rng.integers(4, size=n)
    if kind == "noise":
        images = rng.random((n, 3, SIZE, SIZE)).astype(np.float32)
    elif kind == "checkerboard":
        images = np.empty((n, 3, SIZE, SIZE), dtype=np.float32)
        for i in range(n):
            cells = int(rng.integers(5, 11))
            board = np.empty((3, cells, cells))
            board[:] = (rng.random(3) / 2)[:, None, None]
            second = rng.random(3)[:, None, None]
            board[:, ::2, ::2] = second
            board[:, 1::2, 1::2] = second
            resize = cubic_resize_matrix(cells, SIZE)
            images[i] = resize @ board @ resize.T
    else:
        return np.broadcast_to(rng.random((n, 1, 1, 3)), (n, SIZE, SIZE, 3)).copy()
    out = torch.from_numpy(images)
    for index, gaussian in enumerate(BLURS):
        views = torch.from_numpy(np.flatnonzero(blur == index))
        out[views] = gaussian(out[views])
    return out.permute(0, 2, 3, 1).numpy()


def band_shares(images: np.ndarray) -> np.ndarray:
    """The spatial spectrum's shape: per image, the share of its mean-free grey level's power
    in three bands of spatial frequency (cycles per image: 1-3, 4-11, 12 and up), averaged over
    the images, [3]. Shares, not powers: the colours' contrast, drawn per image, would swamp
    the spectrum's shape in a few hundred draws; the contrast is compared on its own (std)."""
    grey = images.mean(axis=-1)
    grey = grey - grey.mean(axis=(1, 2), keepdims=True)
    power = np.abs(np.fft.fft2(grey)) ** 2
    f = np.fft.fftfreq(SIZE) * SIZE
    radius = np.hypot(f[:, None], f[None, :])
    bands = [(radius >= 1) & (radius < 4), (radius >= 4) & (radius < 12), radius >= 12]
    per_image = np.stack([power[:, band].sum(axis=1) for band in bands], axis=1)
    return (per_image / per_image.sum(axis=1, keepdims=True)).mean(axis=0)


def statistics(images: np.ndarray) -> dict[str, float | np.ndarray]:
    images = images.astype(np.float64)
    return {
        "mean": float(images.mean()),
        "std": float(images.std(axis=(1, 2)).mean()),  # contrast within an image
        "bands": band_shares(images) if images.std() > 0 else None,
    }


@pytest.fixture(scope="module")
def backgrounds() -> dict[str, dict[str, dict]]:
    """Per kind, the statistics of the reference's backgrounds and of ours (PER_KIND each)."""
    rng = np.random.default_rng(0)
    generator = torch.Generator().manual_seed(0)
    out = {}
    for kind in ("noise", "checkerboard", "solid"):
        reference = reference_backgrounds(kind, PER_KIND, rng)
        ours = random_backgrounds(PER_KIND, SIZE, SIZE, generator, (kind,), style="reference")
        out[kind] = {"reference": statistics(reference), "ours": statistics(ours.numpy())}
    return out


@pytest.mark.parametrize("kind", ["noise", "checkerboard", "solid"])
def test_backgrounds_have_the_references_statistics(backgrounds, kind):
    reference, ours = backgrounds[kind]["reference"], backgrounds[kind]["ours"]
    assert ours["mean"] == pytest.approx(reference["mean"], rel=0.1)
    if kind == "solid":
        assert ours["std"] < 1e-9 and reference["std"] < 1e-9  # one colour: rounding only
        return
    assert ours["std"] == pytest.approx(reference["std"], rel=0.1)
    # Every band that holds at least 5 % of the reference's power (the checkerboards' edges
    # beyond 12 cycles hold under 2 %, too little to measure in a few hundred draws).
    for band in np.flatnonzero(reference["bands"] >= 0.05):
        assert ours["bands"][band] == pytest.approx(reference["bands"][band], rel=0.1), band


def test_the_reference_noise_is_nearly_flat_grey(backgrounds):
    """What sets the reference's noise apart from the contrast style: a std of a few
    hundredths around 0.5 (uniform noise averaged by its wide kernels)."""
    reference = backgrounds["noise"]["reference"]
    assert 0.02 < reference["std"] < 0.08
    assert abs(reference["mean"] - 0.5) < 0.01
    contrast = random_backgrounds(64, SIZE, SIZE, torch.Generator().manual_seed(1), ("noise",))
    assert statistics(contrast.numpy())["std"] > 3 * reference["std"]


def test_each_kind_is_a_third_of_the_backgrounds():
    """Solid backgrounds are the flat ones: a third of many draws, as the reference's
    thresholds at 1/3 and 2/3 of one uniform give."""
    images = random_backgrounds(3000, 12, 12, torch.Generator().manual_seed(2), style="reference")
    flat = (images.std(dim=(1, 2)).amax(dim=1) == 0).float().mean()
    assert float(flat) == pytest.approx(1 / 3, abs=0.03)  # 3000 draws: 3.5 sigma
