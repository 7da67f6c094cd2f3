import sys
from pathlib import Path

import pytest

# Test helpers (tests/meshes.py) are imported as plain modules.
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module's tests (``pytestmark =
    pytest.mark.usefixtures("one_torch_thread")``): their tiny models and matrices gain nothing
    from more, and on shared cores spinning worker threads made them some 30-50x slower."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def guidance():
    """The tiny in-process CLIP of seed 0 (tests/tiny_clip.py), one per test module (its text
    cache fills within the module)."""
    from tiny_clip import make_tiny_guidance

    return make_tiny_guidance(seed=0)
