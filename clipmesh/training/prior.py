"""Train a diffusion prior (``clipmesh.guidance.prior.DiffusionPrior``) on paired CLIP embeddings.

The command line is ``python -m clipmesh.training prior`` (``clipmesh.training.__main__``).

Data: two ``.npy`` files with one row per (text, image) pair, ``[N, d]`` float16 or float32 each
(the layout of the public precomputed LAION embeddings). They are memory-mapped, never loaded
whole: every step gathers one batch of rows at sorted random indices (sorted so that the reads
go forward through the file) and L2-normalizes them, since CLIP embeddings are used normalized.
The last ``val_fraction`` of the rows (at least ``MIN_VAL_ROWS``) is held out for validation.

Training: the prior's own denoising loss (``DiffusionPrior.loss``: l2, conditioning dropout for
classifier-free guidance) with AdamW, gradient clipping, and an exponential moving average (EMA)
of the weights. The EMA weights are what validation samples from and what is published as the
model. Validation cosine = mean cosine between DDIM samples of the EMA prior (few steps, for
speed) and the true image embeddings of the held-out rows.

Checkpoint: one file, ``OUT/prior.pt``, replaced atomically (``save_checkpoint``) every
``checkpoint_every`` steps and at the end. Its ``"model"`` entry is the EMA state dict, so the
file is in the published format that ``DiffusionPrior.from_checkpoint`` loads. Resuming is
exact: every random draw of training (batch indices, diffusion steps, noise, dropout) comes from
one seeded ``torch.Generator`` whose state is saved, so a resumed run ends with the same weights
as an uninterrupted one. Validation draws from its own freshly seeded generator, so it does not
perturb the training stream whether or not it runs at a given step.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm import tqdm

from ..guidance.prior import DiffusionPrior, PriorConfig
from ..optim.checkpoint import load_checkpoint, save_checkpoint

__all__ = [
    "CHECKPOINT_FILE",
    "MIN_VAL_ROWS",
    "EmbeddingPairs",
    "PriorTrainingError",
    "TrainResult",
    "TrainSettings",
    "Trainer",
    "train_prior",
    "validation_cosine",
]

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "prior.pt"
MIN_VAL_ROWS = 8

# Training settings that must not change when a run is resumed: they shape the random stream or
# the optimisation itself, so a resumed run with other values would not be "the same run".
_RESUME_FIXED = ("batch", "lr", "weight_decay", "grad_clip", "ema_decay", "seed", "val_fraction")


class PriorTrainingError(ValueError):
    """Bad training input: missing or malformed data, or a checkpoint that does not fit."""


@dataclass
class TrainSettings:
    """How to train. ``steps`` is the total step count (a resumed run continues up to it)."""

    steps: int = 10_000
    batch: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-2
    grad_clip: float = 0.5
    ema_decay: float = 0.999
    val_fraction: float = 0.02
    val_every: int = 500
    val_max: int = 256  # validation rows sampled at most (sampling dominates its cost)
    val_steps: int = 16  # DDIM steps of the validation sampler
    checkpoint_every: int = 1000
    seed: int = 0
    device: str = "cpu"

    def check(self) -> None:
        """Raise PriorTrainingError on values that cannot work."""
        positive = ("steps", "batch", "val_every", "val_max", "val_steps", "checkpoint_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise PriorTrainingError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise PriorTrainingError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise PriorTrainingError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.lr <= 0:
            raise PriorTrainingError(f"lr must be > 0, got {self.lr}")


@dataclass
class TrainResult:
    """What a run ends with. ``losses``: [step, mean loss since the previous entry];
    ``val_cosine``: [step, mean validation cosine]."""

    checkpoint: Path
    step: int
    losses: list[list[float]] = field(default_factory=list)
    val_cosine: list[list[float]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """A JSON-able summary (the command prints it)."""
        return {
            "checkpoint": str(self.checkpoint),
            "step": self.step,
            "loss": self.losses[-1][1] if self.losses else None,
            "val_cosine": self.val_cosine[-1][1] if self.val_cosine else None,
        }


class EmbeddingPairs:
    """Memory-mapped paired embeddings: ``text[i]`` and ``image[i]``, both (N, d).

    Rows [0, n_train) are for training, [n_train, N) for validation.
    """

    def __init__(
        self, text_path: str | os.PathLike, image_path: str | os.PathLike, val_fraction: float
    ) -> None:
        self.text = _open_embeddings(Path(text_path), "text")
        self.image = _open_embeddings(Path(image_path), "image")
        if self.text.shape[0] != self.image.shape[0]:
            raise PriorTrainingError(
                f"{text_path} has {self.text.shape[0]} rows but {image_path} has "
                f"{self.image.shape[0]}: they must be pairs, one row each"
            )
        if self.text.shape[1] != self.image.shape[1]:
            # The prior feeds the text embedding to its transformer as a token of width d.
            raise PriorTrainingError(
                f"text embeddings are {self.text.shape[1]}-d but image embeddings are "
                f"{self.image.shape[1]}-d: the prior needs both of the same CLIP model"
            )
        n = self.text.shape[0]
        n_val = max(math.ceil(val_fraction * n), MIN_VAL_ROWS)
        if n - n_val < 1:
            raise PriorTrainingError(
                f"{n} pairs are too few: {n_val} are held out for validation, none are left"
            )
        self.n_train, self.n_val = n - n_val, n_val

    @property
    def dim(self) -> int:
        """The embedding width d."""
        return int(self.text.shape[1])

    @property
    def rows(self) -> int:
        return int(self.text.shape[0])

    def gather(self, rows: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
        """Rows (k,) (ascending, for forward reads) -> L2-normalized float32 (text, image),
        each (k, d)."""
        idx = np.asarray(rows, dtype=np.int64)
        # Fancy indexing a memmap reads just these rows into memory.
        text = torch.from_numpy(np.asarray(self.text[idx], dtype=np.float32))
        image = torch.from_numpy(np.asarray(self.image[idx], dtype=np.float32))
        return F.normalize(text, dim=-1), F.normalize(image, dim=-1)

    def validation(self, limit: int) -> tuple[Tensor, Tensor]:
        """The first ``limit`` held-out pairs, normalized: (text, image), each (k, d)."""
        k = min(limit, self.n_val)
        return self.gather(np.arange(self.n_train, self.n_train + k))


def _open_embeddings(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise PriorTrainingError(f"{what} embeddings {path}: no such file")
    try:
        array = np.load(path, mmap_mode="r")
    except (ValueError, OSError, EOFError) as error:
        message = f"{what} embeddings {path}: not a readable .npy: {error}"
        raise PriorTrainingError(message) from None
    if not isinstance(array, np.ndarray) or array.ndim != 2:
        shape = getattr(array, "shape", None)
        raise PriorTrainingError(f"{what} embeddings {path}: expected [N, d], got shape {shape}")
    if array.dtype not in (np.float16, np.float32):
        raise PriorTrainingError(
            f"{what} embeddings {path}: expected float16 or float32, got {array.dtype}"
        )
    if array.shape[0] == 0 or array.shape[1] < 2:
        raise PriorTrainingError(f"{what} embeddings {path}: empty ({array.shape})")
    return array


@torch.no_grad()
def validation_cosine(
    prior: DiffusionPrior,
    text: Tensor,
    image: Tensor,
    steps: int | None = 16,
    seed: int = 0,
    ddim: bool = True,
) -> float:
    """Mean cosine between sampled and true image embeddings. text, image (k, d) normalized.

    ``ddim`` True: DDIM (eta 0) with ``steps`` steps; False: ancestral sampling (``steps`` None
    = all T). The conditioning is kept at every step (the conditional model is what training
    fits; the sampler's default drops it at random). The draws come from a generator seeded
    with ``seed``, on the CPU.
    """
    was_training = prior.training
    prior.eval()
    device = prior.betas.device
    generator = torch.Generator().manual_seed(seed)
    text = text.to(device)
    if ddim:
        sampled = prior.sample_ddim(
            text, steps=steps or 50, generator=generator, cond_drop_prob=0.0
        )
    else:
        sampled = prior.sample(text, steps=steps, generator=generator, cond_drop_prob=0.0)
    prior.train(was_training)
    return float(F.cosine_similarity(sampled.cpu(), image.cpu(), dim=-1).mean())


class Trainer:
    """One training run: online model, EMA model, optimizer, random stream, logs."""

    def __init__(
        self, data: EmbeddingPairs, prior_cfg: PriorConfig, settings: TrainSettings
    ) -> None:
        self.data, self.cfg, self.settings = data, prior_cfg, settings
        device = torch.device(settings.device)
        # Seed the initialisation too (a run is a function of its settings), without touching
        # the caller's global random state.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(settings.seed)
            self.model = DiffusionPrior(prior_cfg).to(device).train()
        self.ema = DiffusionPrior(prior_cfg).to(device).eval()
        self.ema.load_state_dict(self.model.state_dict())
        self.ema.requires_grad_(False)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay
        )
        # The one random stream of training; on the CPU so that a seed means the same draws on
        # every device (DiffusionPrior.loss draws on the generator's device, then moves).
        self.generator = torch.Generator().manual_seed(settings.seed)
        self.step = 0
        self.losses: list[list[float]] = []
        self.val_cosine: list[list[float]] = []
        self._loss_sum, self._loss_count = 0.0, 0

    # --- state ---

    def _fixed_settings(self) -> dict[str, Any]:
        return {name: getattr(self.settings, name) for name in _RESUME_FIXED}

    def state(self) -> dict[str, Any]:
        """The checkpoint: ``"model"`` (EMA, the published format) plus what resuming needs."""
        return {
            "model": self.ema.state_dict(),
            "online": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "config": asdict(self.cfg),
            "train": self._fixed_settings(),
            "data": {"rows": self.data.rows, "dim": self.data.dim, "n_val": self.data.n_val},
            "rng": self.generator.get_state(),
            "losses": self.losses,
            "val_cosine": self.val_cosine,
            "loss_window": [self._loss_sum, self._loss_count],
        }

    def load_state(self, state: dict[str, Any], source: Path) -> None:
        """Continue from a checkpoint written by ``state``; refuse one of another run."""
        try:
            saved_cfg, saved_train, saved_data = state["config"], state["train"], state["data"]
        except KeyError:
            raise PriorTrainingError(f"{source}: not a prior training checkpoint") from None
        diffs = _differences(saved_cfg, asdict(self.cfg))
        diffs += _differences(saved_train, self._fixed_settings())
        here = {"rows": self.data.rows, "dim": self.data.dim, "n_val": self.data.n_val}
        diffs += _differences(saved_data, here, prefix="data ")
        if diffs:
            raise PriorTrainingError(
                f"{source} is from a different run; resume needs the same data and config: "
                + "; ".join(diffs)
            )
        device = torch.device(self.settings.device)
        self.model.load_state_dict(state["online"])
        self.ema.load_state_dict(state["model"])
        self.model.to(device)
        self.ema.to(device)
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["rng"])
        self.step = int(state["step"])
        self.losses = [list(x) for x in state["losses"]]
        self.val_cosine = [list(x) for x in state["val_cosine"]]
        self._loss_sum, self._loss_count = (
            float(state["loss_window"][0]),
            int(state["loss_window"][1]),
        )

    # --- steps ---

    def _ema_decay(self) -> float:
        # Warm-up (as in common EMA implementations): early on the average would be dominated
        # by the random initialisation; min(decay, (1 + s) / (10 + s)) forgets it quickly.
        s = self.step
        return min(self.settings.ema_decay, (1 + s) / (10 + s))

    @torch.no_grad()
    def _update_ema(self) -> None:
        decay = self._ema_decay()
        for ema_p, p in zip(self.ema.parameters(), self.model.parameters(), strict=True):
            ema_p.lerp_(p, 1.0 - decay)
        for ema_b, b in zip(self.ema.buffers(), self.model.buffers(), strict=True):
            ema_b.copy_(b)

    def train_step(self) -> float:
        """One optimisation step on a fresh batch; returns its loss."""
        s = self.settings
        rows = torch.randint(0, self.data.n_train, (s.batch,), generator=self.generator)
        text, image = self.data.gather(rows.sort().values.numpy())
        device = self.model.betas.device
        loss = self.model.loss(image.to(device), text.to(device), generator=self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if s.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), s.grad_clip)
        self.optimizer.step()
        self.step += 1
        self._update_ema()
        value = float(loss.detach())
        self._loss_sum += value
        self._loss_count += 1
        return value

    def validate(self) -> float:
        """Validation cosine of the EMA model; logged and recorded with the mean loss."""
        s = self.settings
        text, image = self.data.validation(s.val_max)
        cosine = validation_cosine(self.ema, text, image, steps=s.val_steps, seed=s.seed + 1)
        if self._loss_count:
            self.losses.append([self.step, self._loss_sum / self._loss_count])
            self._loss_sum, self._loss_count = 0.0, 0
        self.val_cosine.append([self.step, cosine])
        loss = self.losses[-1][1] if self.losses else float("nan")
        log.info("step %d: loss %.5f, val cosine %.4f", self.step, loss, cosine)
        return cosine

    def run(self, checkpoint: Path, progress: bool = True) -> TrainResult:
        """Train up to ``settings.steps``; validate and checkpoint on schedule and at the end."""
        s = self.settings
        bar = tqdm(
            total=s.steps, initial=self.step, disable=not progress, desc="prior", leave=False
        )
        cosine = self.val_cosine[-1][1] if self.val_cosine else float("nan")
        try:
            while self.step < s.steps:
                loss = self.train_step()
                if self.step % s.val_every == 0 or self.step == s.steps:
                    cosine = self.validate()
                if self.step % s.checkpoint_every == 0 or self.step == s.steps:
                    save_checkpoint(checkpoint, self.state())
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", val_cos=f"{cosine:.3f}", refresh=False)
        finally:
            bar.close()
        if not self.val_cosine or self.val_cosine[-1][0] != self.step:
            # Nothing left to train (a resume of a finished run): still report a validation.
            self.validate()
            save_checkpoint(checkpoint, self.state())
        return TrainResult(checkpoint, self.step, self.losses, self.val_cosine)


def _differences(saved: dict[str, Any], now: dict[str, Any], prefix: str = "") -> list[str]:
    keys = sorted(set(saved) | set(now))
    return [
        f"{prefix}{k}: checkpoint {saved.get(k)!r}, now {now.get(k)!r}"
        for k in keys
        if saved.get(k) != now.get(k)
    ]


def train_prior(
    text_emb: str | os.PathLike,
    image_emb: str | os.PathLike,
    out_dir: str | os.PathLike,
    settings: TrainSettings | None = None,
    resume: bool = False,
    progress: bool = True,
    **prior_fields: Any,
) -> TrainResult:
    """Train a prior on paired embeddings; the checkpoint goes to ``out_dir/prior.pt``.

    ``prior_fields`` are ``PriorConfig`` fields (depth, heads, dim_head, timesteps, ...);
    ``dim`` defaults to the data's width d and must equal it. With ``resume`` the run continues
    from ``out_dir/prior.pt`` (same data, prior config and fixed settings) up to
    ``settings.steps``.

    Raises:
        PriorTrainingError: bad data, settings or prior fields; with ``resume``, no checkpoint
            or one of another run. CheckpointError (from ``clipmesh.optim.checkpoint``, also a
            ValueError): a damaged checkpoint.
    """
    settings = settings if settings is not None else TrainSettings()
    settings.check()
    data = EmbeddingPairs(text_emb, image_emb, settings.val_fraction)
    known = {f.name for f in fields(PriorConfig)}
    unknown = sorted(set(prior_fields) - known)
    if unknown:
        raise PriorTrainingError(f"unknown prior config fields: {', '.join(unknown)}")
    prior_fields = {k: v for k, v in prior_fields.items() if v is not None}
    dim = prior_fields.setdefault("dim", data.dim)
    if dim != data.dim:
        raise PriorTrainingError(f"dim {dim} differs from the embeddings' width {data.dim}")
    try:
        prior_cfg = PriorConfig(**prior_fields)
        trainer = Trainer(data, prior_cfg, settings)
    except (ValueError, RuntimeError) as error:
        raise PriorTrainingError(f"bad prior config {prior_fields}: {error}") from None
    checkpoint = Path(out_dir) / CHECKPOINT_FILE
    if resume:
        if not checkpoint.is_file():
            raise PriorTrainingError(f"--resume: no checkpoint {checkpoint} to resume from")
        trainer.load_state(load_checkpoint(checkpoint), checkpoint)
        log.info("resumed %s at step %d", checkpoint, trainer.step)
    elif checkpoint.exists():
        log.warning("%s exists and will be replaced (pass resume to continue it)", checkpoint)
    log.info(
        "training a prior on %d pairs (%d held out), d = %d, %s",
        data.n_train,
        data.n_val,
        data.dim,
        asdict(prior_cfg),
    )
    return trainer.run(checkpoint, progress=progress)
