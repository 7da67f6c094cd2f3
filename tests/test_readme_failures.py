"""The README's failure table, the engine's rows: each failure provoked through the engine's
own code, its message matched against the table (tests/readme_table.py).

The Blender side's rows are tests/blender/test_blender_readme_failures.py's. The conditions
are real where they can be on any machine (a worker Python without torch, an empty weights
cache offline, an unknown model name, a guidance whose loss is NaN); a CUDA device low on
memory is not, so that row fakes what the device reports (free and total memory, the name).
"""

import os
import subprocess
import sys
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
import torch
from readme_table import ENGINE, Triggers
from small_runs import small_config, small_sphere

from clipmesh.guidance import ClipGuidance, ModelSpec, OfflineError
from clipmesh.optim.config import preset
from clipmesh.optim.loop import NumericalError, generate
from clipmesh.optim.memory import out_of_memory_message
from clipmesh.protocol import encode, iter_messages
from clipmesh.scene import Scene, SceneObject
from clipmesh.targets import Target
from clipmesh.worker.messages import StartRequest, Streaming, encode_start
from clipmesh.worker.run import Worker

ROOT = Path(__file__).resolve().parents[1]


triggers = Triggers(ENGINE)
TETRAHEDRON_FACES = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])


def start_frame(model: str) -> bytes:
    """A valid start message for one sphere, guided by the CLIP model ``model``."""
    config = dict(
        iterations=2, batch=1, render_res=32, texture_res=16, device="cpu",
        clip_models=[[model, None]],
    )  # fmt: skip
    request = StartRequest("a red apple", [small_sphere()], "draft", config, Streaming(every=1))
    return encode("start", *encode_start(request))


def worker_errors(stdout: bytes) -> list[dict]:
    """The fields of the ``error`` frames among the worker's output."""
    return [m.fields for m in iter_messages(BytesIO(stdout)) if m.type == "error"]


@triggers("object 'Name': its faces have no size to frame ...")
def test_an_object_collapsed_to_a_point_or_with_a_vertex_far_away():
    messages = []
    for vertices in (np.zeros((4, 3)), np.vstack([np.eye(3), [[0.0, 0.0, 3e7]]])):
        with pytest.raises(ValueError) as error:
            SceneObject("Name", vertices, TETRAHEDRON_FACES)
        messages.append(str(error.value))
    return messages


@triggers("texture_res must be an integer in [1, 8192], got ...")
def test_a_setting_or_a_weight_out_of_its_range():
    messages = []
    for changes in ({"texture_res": 100_000}, {"lr": -1.0}, {"high_res": "yes"}):
        with pytest.raises(ValueError) as error:
            preset("draft", **changes)
        messages.append(str(error.value))
    with pytest.raises(ValueError) as error:
        Target(text="blurry", weight=1e6)
    return [*messages, str(error.value)]


@triggers("the worker's Python ... cannot import 'torch'")
def test_a_worker_python_without_torch(tmp_path):
    # The interpreter of a user who has not installed the dependencies: `import torch` fails
    # there (sitecustomize runs at start-up, before the worker imports anything).
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import sys\nsys.modules['torch'] = None\n")
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "clipmesh.worker"],
        input=start_frame("unused"),
        capture_output=True,
        cwd=ROOT,
        env=env,
        timeout=120,
        check=False,
    )
    (error,) = worker_errors(done.stdout)
    assert done.returncode != 0 and error["kind"] == "setup", done.stderr.decode()
    assert "Traceback" not in error["message"]
    return [error["message"]]


@triggers(
    "Cannot load CLIP model ...: the weights are not in the local cache and cannot be downloaded"
)
def test_weights_missing_offline(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    cache = tmp_path / "hf-cache"
    with pytest.raises(OfflineError) as error:
        ClipGuidance([ModelSpec("ViT-B-32", "openai")], cache_dir=cache)
    message = str(error.value)
    # What the table's advice promises the message says: the file, its URL, the cache folder,
    # the command that fetches it.
    assert "open_clip_model.safetensors" in message, message
    assert "https://" in message and str(cache) in message and "hf download" in message
    return [message]


@triggers("cannot load the CLIP model: Unknown open_clip model ...")
def test_an_unknown_clip_model():
    frames_out = BytesIO()
    code = Worker(BytesIO(start_frame("no-such-clip-model")), frames_out).run()
    (error,) = worker_errors(frames_out.getvalue())
    assert code != 0 and error["kind"] == "input"
    assert "no-such-clip-model" in error["message"]
    return [error["message"]]


@triggers("out of memory on cuda:0 (..., 0.3 of 79.1 GiB free) rendering 8 views of 512x512 px")
def test_out_of_memory_on_a_cuda_device(monkeypatch):
    # What the device reports when the run's allocation failed (no such device is needed).
    gib = 2**30
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda index: (0.3 * gib, 79.1 * gib))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda index: "NVIDIA H100 80GB HBM3")
    message = out_of_memory_message(torch.device("cuda:0"), batch=8, render_res=512)
    assert "lower Views (batch) or the render resolution" in message
    return [message]


class NanGuidance:
    """The tiny CLIP, whose loss is NaN at every call: a run that cannot recover."""

    def __init__(self, inner):
        self.inner = inner
        self.input_sizes = inner.input_sizes

    def __getattr__(self, name):  # embedding the targets: the inner guidance's
        return getattr(self.inner, name)

    def loss(self, images, prompts=None, **targets):
        return self.inner.loss(images, prompts, **targets) * float("nan")


@triggers("numerically unstable")
def test_a_run_that_stays_non_finite(guidance):
    with pytest.raises(NumericalError) as error:
        generate(Scene([small_sphere()], "a vase"), small_config(), guidance=NanGuidance(guidance))
    return [str(error.value)]


def test_the_table_has_exactly_the_rows_triggered_here_and_in_blender():
    triggers.assert_covered()
