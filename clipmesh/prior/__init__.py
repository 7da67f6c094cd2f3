"""Training our own diffusion prior (text embedding -> CLIP image embedding).

``python -m clipmesh.prior train --text-emb T.npy --image-emb I.npy --out DIR`` trains a
``clipmesh.guidance.prior.DiffusionPrior`` on paired, memory-mapped CLIP embeddings and writes
``DIR/prior.pt``, loadable with ``DiffusionPrior.from_checkpoint`` (its ``"model"`` entry holds
the EMA weights). See ``clipmesh.prior.train`` for the data layout, the checkpoint and resuming.
"""

from .train import (
    CHECKPOINT_FILE,
    EmbeddingPairs,
    PriorTrainingError,
    Trainer,
    TrainResult,
    TrainSettings,
    train_prior,
    validation_cosine,
)

__all__ = [
    "CHECKPOINT_FILE",
    "EmbeddingPairs",
    "PriorTrainingError",
    "TrainResult",
    "TrainSettings",
    "Trainer",
    "train_prior",
    "validation_cosine",
]
