"""The paper's figures (CLIP R-precision, %) and the rows of its ablation, as reference columns.

Copied from the paper's LaTeX (shared/seed): Table 1 ("Quantitative comparison ... on COCO
caption object generation") and Table 2 ("Ablation study on the R-Precision"). The paper's
CLIP models are OpenAI's; the keys here are architecture names as ``paper_model`` gives them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = [
    "ABLATION_ROWS",
    "TABLE1",
    "TABLE2",
    "TABLE2_GENERATION_MODEL",
    "AblationRow",
    "paper_model",
]

#: Table 1: method -> generation model -> evaluation model -> R-precision (%).
TABLE1: dict[str, dict[str, dict[str, float]]] = {
    "Dream Fields": {
        "ViT-B/16": {"ViT-B/16": 93.5, "ViT-B/32": 59.8},
        "ViT-B/32": {"ViT-B/16": 74.2, "ViT-B/32": 86.6},
    },
    "CLIP-Mesh": {
        "ViT-B/16": {"ViT-B/16": 96.7, "ViT-B/32": 67.8},
        "ViT-B/32": {"ViT-B/16": 75.8, "ViT-B/32": 91.4},
    },
}

#: Table 2 was generated with CLIP ViT-B/16 and evaluated with three models.
TABLE2_GENERATION_MODEL = "ViT-B/16"

#: Table 2: ablation row name -> evaluation model -> R-precision (%).
TABLE2: dict[str, dict[str, float]] = {
    "baseline": {"ViT-B/16": 75.8, "ViT-B/32": 41.8, "ViT-L/14": 50.9},
    "limit-subdivision": {"ViT-B/16": 77.7, "ViT-B/32": 47.7, "ViT-L/14": 53.5},
    "background": {"ViT-B/16": 81.0, "ViT-B/32": 47.7, "ViT-L/14": 58.8},
    "reposition": {"ViT-B/16": 90.1, "ViT-B/32": 60.5, "ViT-L/14": 73.2},
    "high-res": {"ViT-B/16": 92.1, "ViT-B/32": 62.7, "ViT-L/14": 70.5},
    "prior": {"ViT-B/16": 91.5, "ViT-B/32": 77.7, "ViT-L/14": 74.5},
}


@dataclass(frozen=True)
class AblationRow:
    """One row of Table 2: its folder name, its label and the optimizer's switches.

    ``switches`` are :class:`clipmesh.optim.Config` fields; each row keeps the ones before it
    (the table is cumulative). ``prior``: the row adds the diffusion prior's loss.
    """

    name: str
    label: str
    switches: dict[str, bool] = field(default_factory=dict)
    prior: bool = False


_OFF = {"limit_surface": False, "backgrounds": False, "reposition": False, "high_res": False}

#: The rows in the paper's order, each one switch more than the one before.
ABLATION_ROWS: tuple[AblationRow, ...] = (
    AblationRow("baseline", "Baseline method", dict(_OFF)),
    AblationRow("limit-subdivision", "+ Limit subdivision", {**_OFF, "limit_surface": True}),
    AblationRow("background", "+ Background", {**_OFF, "limit_surface": True, "backgrounds": True}),
    AblationRow(
        "reposition",
        "+ Reposition shape",
        {**_OFF, "limit_surface": True, "backgrounds": True, "reposition": True},
    ),
    AblationRow("high-res", "+ 512^2 renders", {key: True for key in _OFF}),
    AblationRow("prior", "+ Prior loss", {key: True for key in _OFF}, prior=True),
)


def paper_model(name: str) -> str | None:
    """The paper's name (``ViT-B/32``) of an open_clip model name, or None if not one of its.

    ``ViT-B-32``, ``ViT-B/32`` and ``ViT-B-32-quickgelu`` all map to ``ViT-B/32``; anything
    else (``hf-hub:`` and ``local-dir:`` models, other architectures) has no paper figure.
    """
    base = name.removesuffix("-quickgelu").replace("/", "-")
    known = {"ViT-B-16": "ViT-B/16", "ViT-B-32": "ViT-B/32", "ViT-L-14": "ViT-L/14"}
    return known.get(base)
