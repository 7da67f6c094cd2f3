"""A tiny open_clip model built in-process (random weights, no download), for tests.

``make_tiny_clip(seed)`` gives a real open_clip ``CLIP`` (ViT image tower, transformer text
tower, open_clip's own tokenizer) with 32-d embeddings and 32^2 inputs: a forward pass takes
milliseconds on a CPU. ``make_tiny_guidance(seed)`` wraps it (or an ensemble of several seeds)
in ``ClipGuidance`` (``guidance_from_models`` wraps any built models). The architecture is
registered with open_clip under ``TINY_MODEL_NAME``, so ``ModelSpec(TINY_MODEL_NAME,
pretrained=path)`` loads it like any other model.
``write_tiny_model_dir(folder)`` saves one as an open_clip ``local-dir:`` folder (config +
safetensors), which another process (the worker) loads by name with no test code:
``python tests/tiny_clip.py FOLDER [SEED]`` does it from the command line.
"""

from __future__ import annotations

import functools
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import open_clip
import torch
from torch import nn

from clipmesh.guidance import ClipGuidance, Tokenizer

TINY_MODEL_NAME = "clipmesh-tiny-test"
TINY_CONFIG = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 2, "width": 64, "patch_size": 8},
    # The full CLIP vocabulary, so open_clip's SimpleTokenizer (BPE) works unchanged.
    "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}


def register_tiny_config() -> str:
    """Register the tiny architecture with open_clip's model-config registry; its name.

    ``open_clip.add_model_config`` (the public way) takes a JSON file whose stem is the model
    name; the registry keeps the parsed config, so the file need not outlive the call.
    """
    if TINY_MODEL_NAME not in open_clip.list_models():
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / f"{TINY_MODEL_NAME}.json"
            path.write_text(json.dumps(TINY_CONFIG))
            open_clip.add_model_config(path)
    return TINY_MODEL_NAME


@functools.cache
def tiny_tokenizer() -> Tokenizer:
    """open_clip's tokenizer for the tiny model (built once: reading the BPE merges is slow)."""
    return open_clip.get_tokenizer(register_tiny_config())


def make_tiny_clip(seed: int = 0) -> tuple[nn.Module, Tokenizer]:
    """(model, tokenizer): a random tiny open_clip CLIP, the same for the same seed.

    The global torch RNG is left as it was.
    """
    name = register_tiny_config()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = open_clip.create_model(name, pretrained=None)
    return model.eval(), tiny_tokenizer()


def guidance_from_models(
    built: Sequence[tuple[nn.Module, Tokenizer]],
    *,
    device: str = "cpu",
    names: Sequence[str | None] | None = None,
) -> ClipGuidance:
    """``ClipGuidance`` over already-built open_clip (model, tokenizer) pairs, with each model's
    input size, mean and std from its own preprocessing config (as ``create_model`` set it)."""
    entries = []
    for model, tokenizer in built:
        pp = open_clip.get_model_preprocess_cfg(model)
        entries.append((model, tokenizer, pp["size"], tuple(pp["mean"]), tuple(pp["std"])))
    return ClipGuidance(models=entries, device=device, names=names)


def make_tiny_guidance(seed: int | Sequence[int] = 0, device: str = "cpu") -> ClipGuidance:
    """``ClipGuidance`` over tiny models: one per seed (a sequence of seeds: an ensemble), each
    named ``TINY_MODEL_NAME`` (what a diffusion prior for them is matched against)."""
    seeds = [seed] if isinstance(seed, int) else list(seed)
    return guidance_from_models(
        [make_tiny_clip(s) for s in seeds], device=device, names=[TINY_MODEL_NAME] * len(seeds)
    )


def write_tiny_model_dir(folder: str | Path, seed: int = 0) -> str:
    """Save a tiny model as an open_clip ``local-dir:`` folder; the model name to load it by."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model, _ = make_tiny_clip(seed)
    config = {"model_cfg": TINY_CONFIG, "preprocess_cfg": {}}
    (folder / "open_clip_config.json").write_text(json.dumps(config))
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(folder / "open_clip_model.safetensors"))
    return f"local-dir:{folder}"


if __name__ == "__main__":
    print(write_tiny_model_dir(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0))
