"""The guidance objective of issue 17 (clipmesh/guidance/objective.py): reference images as
weighted positives, negatives as a hinge on the difference of similarities, per view set.

Against independent references: the paper's text loss written out as it always ran, the
weighted mean and the hinge computed in numpy, finite differences (gradcheck), and a free
embedding optimized under each form to show which one runs away.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from small_runs import small_config, small_sphere
from tiny_clip import make_tiny_guidance

from clipmesh.guidance.objective import Objective, embed_objective, objective_loss
from clipmesh.optim import generate
from clipmesh.scene import Scene, SceneObject
from clipmesh.targets import Target


def unit(*shape: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(*shape, generator=g, dtype=dtype), dim=-1)


def objective(positives, weights, negatives=None, negative_weights=(), margin=0.1) -> Objective:
    negatives = negatives if negatives is not None else positives[:0]
    w = torch.tensor(weights, dtype=positives.dtype)
    return Objective(
        [positives], w / w.sum(), [negatives],
        torch.tensor(negative_weights, dtype=positives.dtype), margin, [],
    )  # fmt: skip


def image(seed: int, size=(40, 56)) -> np.ndarray:
    return np.random.default_rng(seed).random((*size, 3)).astype(np.float32)


def test_the_prompt_alone_is_the_papers_loss_bit_for_bit():
    # What guidance.loss(images, [prompt]) computed before objectives existed.
    e, t = unit(8, 32, seed=1), unit(1, 32, seed=2)
    paper = -(e * t).sum(dim=-1).mean()
    ours = objective_loss([e], objective(t, [1.0]))
    assert torch.equal(ours, paper)


def test_positives_are_a_weighted_mean_and_negatives_a_hinge_on_the_difference():
    e, p, n = unit(6, 16, seed=3), unit(3, 16, seed=4), unit(2, 16, seed=5)
    weights, negative_weights, margin = [1.0, 0.5, 2.0], [0.7, 1.5], 0.3
    got = objective_loss([e], objective(p, weights, n, negative_weights, margin))
    e_, p_, n_ = (x.double().numpy() for x in (e, p, n))
    s_p = (e_ @ p_.T) @ np.array(weights) / sum(weights)  # [B]
    hinge = np.maximum(0.0, e_ @ n_.T - s_p[:, None] + margin)  # [B, J]
    expected = -s_p.mean() + (hinge.mean(0) * np.array(negative_weights)).sum()
    assert float(got) == pytest.approx(expected, abs=1e-6)


def test_the_pull_is_differentiable_as_finite_differences_say():
    p = unit(3, 8, seed=6, dtype=torch.float64)
    target = objective(p, [1.0, 0.5, 2.0])
    e = unit(4, 8, seed=8, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: objective_loss([x], target), (e,))


def test_a_negative_only_pushes_itself_down():
    """The hinge's gradient, in closed form: v_j / B times n_j for each view it is active on,
    nothing where it is not, and nothing through its threshold (the pull is the prompt's)."""
    p, n = unit(2, 8, seed=6, dtype=torch.float64), unit(2, 8, seed=7, dtype=torch.float64)
    e = unit(5, 8, seed=8, dtype=torch.float64).requires_grad_()
    weights, negative_weights, margin = [1.0, 0.5], [1.0, 2.0], 0.0
    pull = objective(p, weights)
    both = objective(p, weights, n, negative_weights, margin)
    (total,) = torch.autograd.grad(objective_loss([e], both), e)
    (alone,) = torch.autograd.grad(objective_loss([e], pull), e)
    with torch.no_grad():
        s_p = (e @ p.T) @ (torch.tensor(weights, dtype=e.dtype) / 1.5)
        active = (e @ n.T - s_p[:, None] + margin > 0).to(e.dtype)  # [B, J]
    assert 0 < float(active.mean()) < 1  # some views each way: both cases are tested
    expected = active * torch.tensor(negative_weights, dtype=e.dtype) / len(e) @ n
    assert torch.allclose(total - alone, expected, atol=1e-12)


def test_a_negative_stops_once_the_view_prefers_the_prompt_by_the_margin():
    p, n = unit(1, 16, seed=9), unit(1, 16, seed=10)
    margin = 0.1
    # A view exactly at the prompt: s_p = 1, cos(e, n) well below 1 - margin.
    e = p.clone().requires_grad_()
    with_negative = objective_loss([e], objective(p, [1.0], n, [5.0], margin))
    without = objective_loss([e], objective(p, [1.0]))
    assert float(with_negative.detach()) == float(without.detach())  # the hinge is 0 ...
    (grad,) = torch.autograd.grad(with_negative, e)
    (grad_alone,) = torch.autograd.grad(objective_loss([e], objective(p, [1.0])), e)
    assert torch.equal(grad, grad_alone)  # ... and so is its gradient


def test_the_hinge_cannot_run_away_where_a_plain_negative_term_does():
    """A free unit embedding, started at the prompt and pushed from a negative close to it,
    under Adam: the hinge settles where the view prefers the prompt by the margin and stays
    near the prompt; a plain +v cos(e, n) term keeps pushing and leaves the prompt behind."""
    p = unit(1, 16, seed=11)
    n = F.normalize(p + 0.6 * unit(1, 16, seed=12), dim=-1)  # a negative close to the prompt
    margin, weight = 0.1, 2.0

    def optimize(loss_of) -> torch.Tensor:
        x = p.clone().requires_grad_()
        adam = torch.optim.Adam([x], lr=0.02)
        for _ in range(1500):
            adam.zero_grad()
            loss_of(F.normalize(x, dim=-1)).backward()
            adam.step()
        return F.normalize(x.detach(), dim=-1)

    hinged = optimize(lambda e: objective_loss([e], objective(p, [1.0], n, [weight], margin)))
    plain = optimize(lambda e: -(e * p).sum() + weight * (e * n).sum())
    s_p, s_n = float(hinged @ p.T), float(hinged @ n.T)
    assert s_p - s_n >= margin - 0.01  # the negative's job is done ...
    assert s_p > 0.9  # ... and the view is still the prompt's
    assert float(plain @ p.T) < 0.5  # the plain term ran off, away from the prompt too


def test_without_a_positive_there_is_nothing_to_pull_toward(guidance):
    with pytest.raises(ValueError, match="nothing to pull toward"):
        embed_objective(guidance, "  ", [], [Target(text="red")])


def test_each_model_embeds_a_reference_image_with_its_own_preprocessing():
    """Against open_clip's own evaluation transform (PIL resize of the shorter side, centre
    crop, normalisation with the member's mean and std), member by member."""
    from open_clip.transform import image_transform
    from PIL import Image

    ensemble = make_tiny_guidance(seed=(0, 1))
    member = ensemble.members[1]
    member.mean.copy_(torch.tensor([0.2, 0.4, 0.6]).view(1, 3, 1, 1))  # its own normalisation
    member.std.copy_(torch.tensor([0.3, 0.2, 0.25]).view(1, 3, 1, 1))
    # A smooth picture (PIL's and torch's bicubic agree on it), wider than tall.
    y, x = np.mgrid[0:90, 0:150] / 90.0
    picture = np.stack([np.sin(3 * x) * 0.5 + 0.5, y, (x + y) / 3], -1).astype(np.float32)
    embedded = ensemble.encode_reference([picture, image(2)])
    assert [tuple(e.shape) for e in embedded] == [(2, 32), (2, 32)]
    pil = Image.fromarray((picture * 255).round().astype(np.uint8))
    for k, m in enumerate(ensemble.members):
        mean, std = m.mean.flatten().tolist(), m.std.flatten().tolist()
        transform = image_transform(m.size[0], is_train=False, mean=mean, std=std)
        with torch.no_grad():
            reference = F.normalize(m.model.encode_image(transform(pil)[None]), dim=-1)[0]
        assert float(embedded[k][0] @ reference) > 0.99
        assert torch.allclose(embedded[k].norm(dim=-1), torch.ones(2))
    assert float(embedded[0][0] @ embedded[1][0]) < 0.99  # two models, two embeddings


class CountingGuidance:
    """The tiny CLIP, counting reference-image embeddings and recording every loss call's
    images with the objective it was scored against."""

    def __init__(self, inner):
        self.inner, self.references, self.calls = inner, 0, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def encode_reference(self, images):
        self.references += len(images)
        return self.inner.encode_reference(images)

    def loss(self, images, prompts=None, **targets):
        self.calls.append((images.detach(), targets.get("objective")))
        return self.inner.loss(images, prompts, **targets)


def coloured(name: str, rgb, offset_x: float, **changes) -> SceneObject:
    """The small sphere moved along x, painted one colour (a 4x4 map)."""
    sphere = small_sphere()
    albedo = np.tile(np.array([*rgb, 1.0]), (4, 4, 1))
    transform = np.eye(4)
    transform[0, 3] = offset_x
    return SceneObject(
        name, sphere.vertices, sphere.faces, sphere.uvs, sphere.uv_faces, albedo=albedo,
        transform=transform, trainable=frozenset({"vertices"}), **changes,
    )  # fmt: skip


def share(images: torch.Tensor, channel: int) -> float:
    """Fraction of pixels where ``channel`` clearly dominates the other two."""
    others = [c for c in range(3) if c != channel]
    dominant = images[..., channel] > images[..., others].max(dim=-1).values + 0.2
    return float(dominant.float().mean())


def test_an_objects_images_and_negatives_reach_only_its_own_framed_views(guidance):
    reference, negative = image(3), image(4)
    red = coloured(
        "Red", (0.9, 0.05, 0.05), -10.0,
        images=[Target(image=reference, label="ref")],
        negatives=[Target(text="blurry", weight=2.0), Target(image=negative, label="neg")],
    )  # fmt: skip
    blue = coloured("Blue", (0.05, 0.05, 0.9), 10.0, prompt="a blue ball")
    spy = CountingGuidance(guidance)
    # The exact lens: the objects as large as the sampled field of view makes them, so that
    # each shows in its views at 48 px.
    config = small_config(
        iterations=3, backgrounds=False, render_res=48, lr=0.0, distance=(3.0, 4.0), lens="exact"
    )
    generate(Scene([red, blue], "two balls"), config, guidance=spy)
    assert spy.references == 2  # the two images, embedded once for the whole run
    by_views: dict[str, list[torch.Tensor]] = {}
    for images, scored in spy.calls:
        by_views.setdefault(scored.describe(), []).append(images)
    assert len(by_views) == 3  # the scene's, Red's and Blue's
    red_views = [k for k in by_views if "ref" in k]
    assert red_views == ["toward image ref (56x40) x1; away from 'blurry' x2, image neg (56x40) x1"]
    scene_views = by_views.pop("toward 'two balls' x1")
    blue_views = by_views.pop("toward 'a blue ball' x1")
    red_images = torch.cat(by_views.pop(red_views[0]))
    # Red's targets were scored on views framed on Red: red fills them, blue is absent ...
    assert share(red_images, 0) > 0.05 and share(red_images, 2) < 0.005
    # ... and the others never saw them: Blue's views are Blue's, the scene's show both.
    blue_images = torch.cat(blue_views)
    assert share(blue_images, 2) > 0.05 and share(blue_images, 0) < 0.005
    scene_images = torch.cat(scene_views)
    assert share(scene_images, 0) > 0.0003 and share(scene_images, 2) > 0.0003


def test_an_object_with_negatives_alone_is_framed_and_pulled_toward_the_scenes_targets(
    guidance,
):
    reference = image(5)
    alone = coloured("Plain", (0.5, 0.5, 0.5), 0.0, negatives=[Target(text="red")])
    spy = CountingGuidance(guidance)
    scene = Scene([alone], "", images=[Target(image=reference, label="scene", weight=0.5)])
    result = generate(scene, small_config(iterations=2), guidance=spy)
    described = sorted({scored.describe() for _, scored in spy.calls})
    assert described == [
        "toward image scene (56x40) x0.5",
        "toward image scene (56x40) x0.5; away from 'red' x1",
    ]
    assert np.isfinite(result.losses).all()


def test_an_image_only_scene_needs_no_prompt_but_a_scene_needs_one_or_the_other():
    sphere = small_sphere()
    Scene([sphere], "", images=[Target(image=image(6))])
    with pytest.raises(ValueError, match="give a prompt or a reference image"):
        Scene([sphere], " ", negatives=[Target(text="red")])
    with pytest.raises(ValueError, match="its images hold texts"):
        Scene([sphere], "a", images=[Target(text="red")])
