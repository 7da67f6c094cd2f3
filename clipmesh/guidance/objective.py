"""What one set of views is scored against: positives pulled toward, negatives pushed from.

The paper's L_CLIP is minus the cosine similarity of a view's embedding ``e`` to the prompt's.
With reference images and negatives (``clipmesh.targets``), per view and per model:

    s_p = sum_k w_k cos(e, p_k) / sum_k w_k               (the prompt, weight 1, and images)
    L   = -s_p + sum_j v_j max(0, cos(e, n_j) - [s_p] + m) (negatives n_j, weights v_j)

(``[s_p]``: the same value without a gradient), averaged over the views, then over the
ensemble's models.

- The positives are a weighted *mean*: adding a reference image does not change the loss's
  scale, so the learning rate and the Laplacian's weight, tuned for the paper's text-only
  loss, keep their meaning. With the prompt alone it is the paper's loss, bit for bit.
- A negative is a hinge on the *difference* of similarities, with margin ``m``
  (``Config.negative_margin``): it acts while a view is not at least ``m`` closer to what is
  wanted than to the negative, and stops there. So it cannot run away: a plain ``+cos(e, n)``
  term would keep pushing the renders toward whatever lies opposite the negative in CLIP's
  space, away from the prompt too, for as long as the run lasts; the hinge is bounded (0 to
  ``v (2 + m)``) and its optimum is any view that prefers the prompt by the margin. Its
  threshold ``[s_p] - m`` follows the view but passes no gradient: the negative pushes
  itself down and does not also pull toward the prompt (which, for a negative close to the
  prompt, "red" beside "a red cube", made the run redder, not less red). A
  difference, not an absolute threshold, because CLIP's cosines have no common scale across
  models (matching image-text pairs score about 0.3 under OpenAI's ViT-B/32, far more under
  the shipped offline models) while "closer to this than to that" means the same in each.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..targets import Target

__all__ = ["Objective", "embed_objective", "objective_loss"]


@dataclass
class Objective:
    """The embedded targets of one set of views, per model of the ensemble.

    Attributes:
        positives: per model a [K, D_m] float32 tensor of unit embeddings (K >= 1).
        weights: [K] the positives' weights, summing to 1.
        negatives: per model a [J, D_m] tensor of unit embeddings (J may be 0).
        negative_weights: [J] the negatives' weights.
        margin: the hinge's margin, in cosine units.
        names: what the K positives and then the J negatives are, with their weights.
    """

    positives: list[Tensor]
    weights: Tensor
    negatives: list[Tensor]
    negative_weights: Tensor
    margin: float
    names: list[str]

    def describe(self) -> str:
        """One line for the log: 'toward ...; away from ...'."""
        wanted = self.names[: len(self.weights)]
        unwanted = self.names[len(self.weights) :]
        return "toward " + ", ".join(wanted) + ("; away from " + ", ".join(unwanted)
                                                if unwanted else "")  # fmt: skip


def _embed(guidance, targets: Sequence[Target]) -> list[Tensor]:
    """Per model the [N, D_m] unit embeddings of texts and images, in the targets' order."""
    texts = [t.text for t in targets if not t.is_image]
    images = [t.image for t in targets if t.is_image]
    by_text = guidance.encode_text(texts) if texts else None
    by_image = guidance.encode_reference(images) if images else None
    out = []
    for k in range(len(guidance.members)):
        text_rows = iter(by_text[k] if texts else ())
        image_rows = iter(by_image[k] if images else ())
        out.append(torch.stack([next(image_rows if t.is_image else text_rows) for t in targets]))
    return out


def embed_objective(
    guidance,
    prompt: str | None,
    images: Sequence[Target] = (),
    negatives: Sequence[Target] = (),
    *,
    margin: float = 0.1,
) -> Objective:
    """Embed a view set's targets once: the prompt (weight 1, if any) and the images as
    positives, the negatives as they are. ``guidance`` is a ``ClipGuidance``.

    Raises:
        ValueError: without any positive.
    """
    positives = ([Target(text=prompt)] if prompt and prompt.strip() else []) + list(images)
    if not positives:
        raise ValueError("nothing to pull toward: give a prompt or a reference image")
    device = guidance.device
    weights = torch.tensor([t.weight for t in positives], dtype=torch.float32, device=device)
    wanted = _embed(guidance, positives)
    empty = [torch.zeros(0, p.shape[1], device=device) for p in wanted]
    return Objective(
        positives=wanted,
        weights=weights / weights.sum(),
        negatives=_embed(guidance, negatives) if negatives else empty,
        negative_weights=torch.tensor(
            [t.weight for t in negatives], dtype=torch.float32, device=device
        ),
        margin=float(margin),
        names=[f"{t.describe()} x{t.weight:g}" for t in (*positives, *negatives)],
    )


def objective_loss(image_embeddings: Sequence[Tensor], objective: Objective) -> Tensor:
    """The loss of the module's doc, a scalar; differentiable in the embeddings.

    Args:
        image_embeddings: per model the [B, D_m] unit embeddings of the B views.
        objective: the view set's targets.
    """
    if len(image_embeddings) != len(objective.positives):
        raise ValueError(
            f"{len(image_embeddings)} embeddings for {len(objective.positives)} models"
        )
    per_model = []
    for e, positives, negatives in zip(
        image_embeddings, objective.positives, objective.negatives, strict=True
    ):
        # Elementwise products summed, not a matmul: with the prompt alone this is the
        # paper's loss in the very operations it always ran, so seeded runs stay the same.
        wanted = ((e[:, None, :] * positives[None]).sum(dim=-1) * objective.weights).sum(dim=-1)
        loss = -wanted.mean()
        if len(negatives):
            unwanted = (e[:, None, :] * negatives[None]).sum(dim=-1)  # [B, J]
            # The threshold moves with the view but carries no gradient: the hinge pushes the
            # negative down and nothing else. With its gradient, an active negative would
            # also double the pull toward the prompt, and where the two are close ("a red
            # cube", "red") that pull wins: the run got redder for the negative "red".
            threshold = wanted.detach()[:, None] - objective.margin
            hinge = torch.relu(unwanted - threshold)
            loss = loss + (hinge.mean(dim=0) * objective.negative_weights).sum()
        per_model.append(loss)
    return torch.stack(per_model).mean()
