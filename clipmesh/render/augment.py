"""Image-space augmentations of the paper (docs/METHOD.md, "Augmentations").

Random backgrounds behind each view, the over-operator, antialiased downsampling of the 512^2
renders to CLIP's input size, and the Gaussian blur of the texture maps. Images are
channels-last ``[B,H,W,C]`` floats, row 0 at the top (docs/RENDERING.md); everything is batched
(no Python loop over views) and differentiable where an input requires grad.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = [
    "BACKGROUND_KINDS",
    "BACKGROUND_STYLES",
    "REFERENCE_BLURS",
    "composite",
    "downsample",
    "gaussian_blur",
    "gaussian_kernel",
    "random_backgrounds",
]

BACKGROUND_KINDS = ("noise", "checkerboard", "solid")
#: How each kind is made (``random_backgrounds``): as the reference implementation makes it,
#: or with the noise's contrast fixed and hard-edged checkerboards.
BACKGROUND_STYLES = ("reference", "contrast")
#: The reference's blurs (CLIP-Mesh ``utils/camera.py``: torchvision ``GaussianBlur``), as
#: (taps, sigma in pixels), one of them equally likely for each noise or checkerboard view.
REFERENCE_BLURS = ((11, 5.0), (11, 2.0), (5, 5.0), (5, 2.0))
#: The reference's checkerboards: a board of 5 to 10 cells a side (uniform integers).
_REFERENCE_CELLS = (5, 10)
_REFERENCE_TAPS = max(taps for taps, _ in REFERENCE_BLURS)


def _blurred_noise(
    n: int,
    height: int,
    width: int,
    sigma_px: torch.Tensor,
    generator: torch.Generator,
    contrast: float,
    device: torch.device,
) -> torch.Tensor:
    """[n,H,W,3] Gaussian white noise blurred by a Gaussian of std ``sigma_px`` [n] pixels.

    The blur is a product in the Fourier domain: exact for any sigma at the same cost (a
    spatial kernel for sigma ~ 15 px would need ~90 taps), and its circular boundary is no
    artefact for noise, which is stationary: the result is simply a periodic noise texture.
    Blurring shrinks the noise's amplitude by a sigma-dependent factor, so each view is
    rescaled to a standard deviation of ``contrast`` around grey 0.5 (then clamped to [0, 1]):
    every blur keeps a visible pattern. The noise is drawn on the generator's device, the rest
    computed on ``device``.
    """
    noise = torch.randn(n, 3, height, width, generator=generator, device=generator.device)
    noise = noise.to(device)
    fy = torch.fft.fftfreq(height, device=device)  # cycles per pixel
    fx = torch.fft.rfftfreq(width, device=device)
    freq2 = fy[:, None] ** 2 + fx[None, :] ** 2  # [H, W//2+1]
    # The Fourier transform of a unit-area Gaussian of std s is exp(-2 pi^2 s^2 f^2).
    gain = torch.exp(-2 * math.pi**2 * sigma_px.to(device)[:, None, None, None] ** 2 * freq2)
    blurred = torch.fft.irfft2(torch.fft.rfft2(noise) * gain, s=(height, width))
    blurred = blurred - blurred.mean(dim=(1, 2, 3), keepdim=True)
    std = blurred.std(dim=(1, 2, 3), keepdim=True).clamp_min(1e-12)
    images = (0.5 + contrast * blurred / std).clamp(0.0, 1.0)
    return images.permute(0, 2, 3, 1)


def _keys_cubic(x: torch.Tensor) -> torch.Tensor:
    """Keys' cubic convolution kernel (a = -0.5), support [-2, 2]: resize_right's ``cubic``."""
    x = x.abs()
    near = (1.5 * x - 2.5) * x * x + 1.0
    far = ((-0.5 * x + 2.5) * x - 4.0) * x + 2.0
    return torch.where(x <= 1.0, near, torch.where(x < 2.0, far, torch.zeros_like(x)))


def _cubic_upsampling(cells: torch.Tensor, size: int, columns: int) -> torch.Tensor:
    """[k,size,columns] matrices that resize a row of ``cells`` [k] values (zero beyond) to
    ``size`` pixels as resize_right does by default: pixel o samples the input at
    ``(o + 0.5) cells / size - 0.5`` (pixel centres aligned) through the Keys cubic, with the
    input zero-padded, so the outer half cell darkens towards the border."""
    cells_f = cells.to(torch.float32)[:, None, None]
    pixels = torch.arange(size, dtype=torch.float32, device=cells.device)[None, :, None]
    index = torch.arange(columns, dtype=torch.float32, device=cells.device)[None, None, :]
    weights = _keys_cubic((pixels + 0.5) * cells_f / size - 0.5 - index)
    return torch.where(index < cells_f, weights, torch.zeros_like(weights))


@functools.lru_cache(maxsize=8)
def _reference_blur_table(device: torch.device) -> torch.Tensor:
    """[len(REFERENCE_BLURS), T] the reference's blurs' taps, the shorter kernels centred in
    zeros. Made once per device (callers only read it), outside any inference mode."""
    with torch.inference_mode(False):
        table = torch.zeros(len(REFERENCE_BLURS), _REFERENCE_TAPS, dtype=torch.float32)
        for i, (taps, sigma) in enumerate(REFERENCE_BLURS):
            start = (_REFERENCE_TAPS - taps) // 2
            table[i, start : start + taps] = gaussian_kernel(taps, sigma)
        return table.to(device)


def _reference_blur_taps(blur: torch.Tensor) -> torch.Tensor:
    """[k,T] taps of each view's blur (an index into ``REFERENCE_BLURS`` [k]), the shorter
    kernels centred in zeros, so one convolution serves all views."""
    return _reference_blur_table(blur.device)[blur]


def _blur_axis(x: torch.Tensor, taps: torch.Tensor, dim: int) -> torch.Tensor:
    """[k,C,H,W] blurred along H (``dim`` 2) or W (3) by each view's taps [k,T], T odd.

    Reflect padding (torchvision's ``gaussian_blur``, which the reference used); a side too
    short to reflect (at most T // 2 pixels) repeats its edge instead. With zero taps outside
    a shorter kernel the result is that kernel's with its own padding: the reflected pixels
    it reads are the same.
    """
    k, c = x.shape[:2]
    half = taps.shape[1] // 2
    mode = "reflect" if x.shape[dim] > half else "replicate"
    pad = (half, half, 0, 0) if dim == 3 else (0, 0, half, half)
    shape = (k * c, 1, 1, -1) if dim == 3 else (k * c, 1, -1, 1)
    weight = taps.to(x.dtype).repeat_interleave(c, dim=0).view(shape)
    padded = F.pad(x.reshape(1, k * c, *x.shape[2:]), pad, mode=mode)
    return F.conv2d(padded, weight, groups=k * c).reshape(x.shape)


def _reference_backgrounds(
    n: int,
    height: int,
    width: int,
    generator: torch.Generator,
    kinds: tuple[str, ...],
    noise_generator: torch.Generator | None,
    device: torch.device,
) -> torch.Tensor:
    """[n,H,W,3] float32 backgrounds as the reference makes them (``random_backgrounds``)."""
    gen_device = generator.device
    choice = torch.randint(len(kinds), (n,), generator=generator, device=gen_device)
    kind_drawn = torch.tensor([BACKGROUND_KINDS.index(k) for k in kinds], device=gen_device)[choice]
    # Per view: the board's base colour (3), its second colour or the solid colour (3), the
    # cell count, the blur; in float64 so that u * 6 never rounds up to 6.
    u = torch.rand(n, 8, generator=generator, dtype=torch.float64, device=gen_device)
    cells = _REFERENCE_CELLS[0] + torch.floor(
        u[:, 6] * (_REFERENCE_CELLS[1] - _REFERENCE_CELLS[0] + 1)
    )
    cells = cells.clamp_max(_REFERENCE_CELLS[1]).long()
    blur = torch.floor(u[:, 7] * len(REFERENCE_BLURS)).clamp_max(len(REFERENCE_BLURS) - 1).long()
    colours = u[:, :6].to(device=device, dtype=torch.float32)
    base, second = colours[:, 0:3] / 2, colours[:, 3:6]

    out = second[:, None, None, :].expand(n, height, width, 3).clone()  # solid: one colour

    # Found on the drawing device (the CPU in the optimizer): no wait on a GPU here.
    boards = (kind_drawn == BACKGROUND_KINDS.index("checkerboard")).nonzero().squeeze(1)
    if len(boards):
        side = _REFERENCE_CELLS[1]
        k_cells, k_blur = cells[boards].to(device), blur[boards].to(device)
        taps = _reference_blur_taps(k_blur)
        # The board: the second colour where row + column is even, the base colour elsewhere,
        # zero past its own size (the resize's padding). Upsampling and blur are linear and
        # separable, so both fold into one [size, cells] matrix per axis.
        views = boards.to(device)
        index = torch.arange(side, device=device)
        even = (index[:, None] + index[None, :]) % 2 == 0  # [side, side]
        inside = index[None, :] < k_cells[:, None]  # [k, side]
        inside = inside[:, :, None] & inside[:, None, :]  # [k, side, side]
        board = torch.where(even, second[views, :, None, None], base[views, :, None, None])
        board = board * inside[:, None]  # [k,3,side,side]
        rows = _cubic_upsampling(k_cells, height, side)[:, None]  # [k,1,H,side]
        cols = _cubic_upsampling(k_cells, width, side)[:, None]  # [k,1,W,side]
        rows = _blur_axis(rows, taps, dim=2)[:, 0]
        cols = _blur_axis(cols, taps, dim=2)[:, 0]
        images = torch.einsum("khi,kcij,kwj->khwc", rows, board, cols)
        out = out.index_copy(0, views, images)

    noise_views = (kind_drawn == BACKGROUND_KINDS.index("noise")).nonzero().squeeze(1)
    if len(noise_views):
        source = noise_generator if noise_generator is not None else generator
        k = len(noise_views)
        noise = torch.rand(k, 3, height, width, generator=source, device=source.device)
        taps = _reference_blur_taps(blur[noise_views].to(device))
        noise = _blur_axis(_blur_axis(noise.to(device), taps, dim=3), taps, dim=2)
        out = out.index_copy(0, noise_views.to(device), noise.permute(0, 2, 3, 1))
    return out


def random_backgrounds(
    n: int,
    height: int,
    width: int,
    generator: torch.Generator,
    kinds: Sequence[str] = BACKGROUND_KINDS,
    *,
    style: str = "contrast",
    noise_generator: torch.Generator | None = None,
    noise_sigma: tuple[float, float] = (0.002, 0.03),
    noise_contrast: float = 0.25,
    checker_cells: tuple[float, float] = (4.0, 16.0),
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """One random background per view (after Dream Fields; docs/METHOD.md): [B,H,W,3] in [0, 1].

    Each view draws its kind uniformly from ``kinds``. With ``style="reference"``, as the
    reference implementation (CLIP-Mesh ``utils/camera.py`` ``get_random_bg``) makes them,
    in pixels at any image size, each blur one of ``REFERENCE_BLURS``:

    - ``"noise"``: uniform noise in [0, 1] per channel and pixel, blurred: nearly flat grey
      (std 0.03 to 0.07 around 0.5 for the four blurs).
    - ``"checkerboard"``: a board of 5 to 10 cells a side, the cells where row + column is
      even of a uniform random colour, the others of one darkened to [0, 0.5], resized to
      the image by resize_right's default (Keys cubic, zero padding: a smooth lattice with
      borders darkening over half a cell), then blurred. The cubic's lobes may overshoot
      [0, 1] by a few thousandths, as the reference's do.
    - ``"solid"``: one uniform random colour.

    The per-view draws are 8 numbers a view (and the kind); the noise is ``n_noise x 3 x H x
    W`` uniforms. With ``style="contrast"`` (the default; what the shipped offline models
    were trained on):

    - ``"noise"``: white Gaussian noise per channel, blurred by a Gaussian whose std is
      log-uniform in ``noise_sigma`` (fractions of the shorter image side: 1 to 15 px at
      512^2, i.e. 0.45 to 7 px after downsampling to CLIP's 224^2), rescaled to a std of
      ``noise_contrast`` around 0.5 and clamped to [0, 1] (see ``_blurred_noise``).
    - ``"checkerboard"``: two uniform random colours, square cells with a cell count along the
      shorter side uniform in ``checker_cells`` (any real, so cells are not whole pixels),
      at a random phase.
    - ``"solid"``: one uniform random colour.

    Args:
        n, height, width: B, H, W.
        generator: the per-view draws (kinds, colours, cells, phases, blurs: 11 numbers a
            view), on its device; they do not depend on which kinds came out.
        noise_generator: the white noise of the noise views; by default ``generator``. A
            generator on ``device`` keeps the [k,3,H,W] draw off the host when the images are
            made on a GPU.
        kinds: a non-empty subset of ``BACKGROUND_KINDS``, each equally likely.
        style: one of ``BACKGROUND_STYLES`` (above). ``noise_sigma``, ``noise_contrast`` and
            ``checker_cells`` are the ``"contrast"`` style's.
        device: where the images are computed and returned; by default the generator's.

    Returns:
        [B,H,W,3] tensor of ``dtype`` on ``device``, not requiring grad.
    """
    kinds = tuple(kinds)
    unknown = set(kinds) - set(BACKGROUND_KINDS)
    if not kinds or unknown:
        raise ValueError(f"kinds must be a non-empty subset of {BACKGROUND_KINDS}, got {kinds}")
    if style not in BACKGROUND_STYLES:
        raise ValueError(f"style must be one of {BACKGROUND_STYLES}, got {style!r}")
    gen_device = generator.device
    device = torch.device(device) if device is not None else gen_device
    if style == "reference":
        out = _reference_backgrounds(n, height, width, generator, kinds, noise_generator, device)
        return out.to(dtype=dtype)
    choice = torch.randint(len(kinds), (n,), generator=generator, device=gen_device)
    kind_drawn = torch.tensor([BACKGROUND_KINDS.index(k) for k in kinds], device=gen_device)[choice]
    # Per view: colour A (3), colour B (3), cell count, phase x, phase y, noise sigma.
    u_drawn = torch.rand(n, 10, generator=generator, device=gen_device)
    kind, u = kind_drawn.to(device), u_drawn.to(device)  # small: the images are made on device
    colour_a, colour_b = u[:, 0:3], u[:, 3:6]

    # Checkerboard (and solid colour, which is a checkerboard of one colour) for every view:
    # cheap, and it keeps the view's parameters independent of the other views' kinds.
    short = min(height, width)
    cells = checker_cells[0] + (checker_cells[1] - checker_cells[0]) * u[:, 6]
    cell_px = short / cells  # [n]
    rows = torch.arange(height, device=device, dtype=torch.float32) + 0.5
    cols = torch.arange(width, device=device, dtype=torch.float32) + 0.5
    ri = torch.floor(rows[None, :] / cell_px[:, None] + u[:, 7:8])  # [n, H]
    ci = torch.floor(cols[None, :] / cell_px[:, None] + u[:, 8:9])  # [n, W]
    parity = torch.remainder(ri[:, :, None] + ci[:, None, :], 2.0)[..., None]  # [n, H, W, 1]
    second = (kind == BACKGROUND_KINDS.index("checkerboard"))[:, None, None, None]
    out = torch.where(second & (parity > 0.5), colour_b[:, None, None], colour_a[:, None, None])

    # Found on the drawing device (the CPU in the optimizer): no wait on a GPU here.
    noise_views = (kind_drawn == BACKGROUND_KINDS.index("noise")).nonzero().squeeze(1)
    if len(noise_views):
        lo, hi = (math.log(s * short) for s in noise_sigma)
        sigma_px = torch.exp(lo + (hi - lo) * u_drawn[noise_views, 9])
        noise = _blurred_noise(
            len(noise_views),
            height,
            width,
            sigma_px,
            noise_generator if noise_generator is not None else generator,
            noise_contrast,
            device,
        )
        out = out.index_copy(0, noise_views.to(device), noise.to(out.dtype))
    return out.to(dtype=dtype, device=device)


def composite(rgb: torch.Tensor, alpha: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """The over-operator with straight (not premultiplied) colour: ``rgb a + bg (1 - a)``.

    Args:
        rgb: [B,H,W,3] foreground colour, not multiplied by alpha.
        alpha: [B,H,W,1] coverage / opacity in [0, 1].
        background: [B,H,W,3], or anything broadcastable ([3], [B,1,1,3]).

    Returns:
        [B,H,W,3]; exactly ``rgb`` where alpha is 1 and exactly ``background`` where it is 0
        (so a lerp written as bg + a (rgb - bg), which rounds at a = 1, is not used).
        Differentiable in all three.
    """
    return rgb * alpha + background * (1.0 - alpha)


def downsample(
    images: torch.Tensor, size: int | tuple[int, int], mode: str = "bicubic"
) -> torch.Tensor:
    """Antialiased resize of [B,H,W,C] images to [B,size,size,C] (docs/METHOD.md, "Augmentations").

    ``torch.nn.functional.interpolate`` with ``antialias=True``: when shrinking, the kernel is
    stretched by the scale factor (a proper low-pass filter, as PIL's ``Image.resize``, which it
    matches), not point-sampled. ``"bicubic"`` (Keys, a = -0.5, negative lobes like Lanczos, so
    values may overshoot [0, 1] slightly at sharp edges) is the default, being the closer of the
    two to the reference's Lanczos2 (both have a support of 2 output pixels); ``"bilinear"``
    (a triangle filter, blurrier) is faster. On CPU (2 shared cores, torch 2.14.1), 25 x 512^2
    x 3 -> 224^2, median forward + backward: bicubic 1.3-1.5x bilinear (e.g. 138 + 361 ms
    against 113 + 272 ms); the backward pass dominates both.

    The channels-first view is a permute of the channels-last input, which is exactly a
    channels_last-strided NCHW tensor: no copy is made, the kernel runs in that layout and its
    channels_last output, permuted back, is a contiguous [B,size,size,C] tensor.
    Differentiable.

    Args:
        images: [B,H,W,C].
        size: output side (square) or (height, width).
        mode: "bicubic" or "bilinear".
    """
    if mode not in ("bicubic", "bilinear"):
        raise ValueError(f"mode must be 'bicubic' or 'bilinear', got {mode!r}")
    out_size = (size, size) if isinstance(size, int) else tuple(size)
    channels_first = images.permute(0, 3, 1, 2)
    resized = F.interpolate(
        channels_first, size=out_size, mode=mode, align_corners=False, antialias=True
    )
    return resized.permute(0, 2, 3, 1)


def gaussian_kernel(
    kernel: int, sigma: float, dtype: torch.dtype = torch.float32, device=None
) -> torch.Tensor:
    """[kernel] normalized 1D Gaussian taps at integer offsets -(k-1)/2 .. (k-1)/2.

    The same taps as torchvision's ``gaussian_blur`` (and so the reference implementation's
    ``GaussianBlur(5, sigma=3)``). With k = 5 and sigma = 3 the kernel is nearly a box:
    [0.178, 0.210, 0.222, 0.210, 0.178].
    """
    if kernel < 1 or kernel % 2 == 0:
        raise ValueError(f"kernel must be odd and positive, got {kernel}")
    x = torch.arange(kernel, dtype=torch.float64) - (kernel - 1) / 2
    taps = torch.exp(-0.5 * (x / sigma) ** 2)
    return (taps / taps.sum()).to(dtype=dtype, device=device)


def gaussian_blur(
    tex: torch.Tensor, kernel: int = 5, sigma: float = 3.0, padding: str = "reflect"
) -> torch.Tensor:
    """Separable Gaussian blur of texture maps (docs/METHOD.md: kernel 5, sigma 3).

    Args:
        tex: [H,W,C] or [B,H,W,C] (channels last, any C: RGBA, normals).
        kernel: odd tap count; sigma: std in texels.
        padding: "reflect" (default: mirror about the edge texel, as torchvision's
            gaussian_blur, which the reference implementation used) or "replicate" (repeat
            the edge texel, as a clamp-to-edge sampler sees the texture). Both keep a constant
            map constant; neither mixes opposite edges (UV charts need not wrap). Reflect needs
            H, W > kernel // 2.

    Returns:
        Same shape and dtype as ``tex``; differentiable. Two depthwise 1D convolutions
        (2k instead of k^2 multiply-adds per texel).
    """
    if padding not in ("reflect", "replicate"):
        raise ValueError(f"padding must be 'reflect' or 'replicate', got {padding!r}")
    unbatched = tex.dim() == 3
    x = tex.unsqueeze(0) if unbatched else tex
    _, h, w, c = x.shape
    half = kernel // 2
    if padding == "reflect" and (h <= half or w <= half):
        raise ValueError(f"reflect padding of {half} needs a texture larger than {h}x{w}")
    taps = gaussian_kernel(kernel, sigma, x.dtype, x.device)
    x = x.permute(0, 3, 1, 2)  # NCHW view of the channels-last data
    x = F.pad(x, (half, half, half, half), mode=padding)
    x = F.conv2d(x, taps.view(1, 1, 1, kernel).expand(c, 1, 1, kernel), groups=c)  # along W
    x = F.conv2d(x, taps.view(1, 1, kernel, 1).expand(c, 1, kernel, 1), groups=c)  # along H
    out = x.permute(0, 2, 3, 1)
    return out[0] if unbatched else out
