"""Host sync points (clipmesh/device_check/sync_points.py): the counter, and the optimizer
iteration's budget of them, held on the CPU (on a GPU each one is a wait)."""

from __future__ import annotations

import torch
from small_runs import small_config

from clipmesh.device_check.sync_points import count
from clipmesh.optim.loop import generate
from clipmesh.scene import Scene, template_sphere


def test_the_counter_finds_each_kind_of_wait_and_nothing_else():
    x = torch.arange(10.0)

    def run(mark):
        mark()
        y = (x * 2 + 1).exp().sum(0)  # arithmetic: no wait
        x[x > 4]  # boolean mask: its size is read back
        torch.nonzero(x)
        float(y)  # .item()
        x.tolist()
        x[torch.tensor([1, 2])]  # integer index: no wait
        mark()
        x.tolist()  # after the last mark: not counted

    points = count(run)
    assert points.calls == 1
    assert dict(points.by_op) == {"index": 1, "nonzero": 1, "_local_scalar_dense": 1, "tolist": 1}
    assert all("test_sync_points" not in line for line in points.by_line)  # engine lines only


def test_only_the_named_devices_tensors_count():
    def run(mark):
        mark()
        torch.arange(3.0).tolist()
        mark()

    assert count(run, device_type="cuda").total == 0 and count(run).total == 1


def test_an_optimizer_iteration_waits_on_the_host_at_most_24_times(guidance):
    # 66 before the renderer kept its masks uncompacted (antialias, depth peeling), the loop
    # read the loss once and the topology-only sorts moved out of the loop (docs/BENCHMARKS.md).
    config = small_config(iterations=4, progress_every=1, checkpoint_every=0)
    config.texture_filter = "linear-mipmap-linear"
    scene = Scene([template_sphere()], "a chair")
    points = count(
        lambda mark: generate(scene, config, guidance=guidance, on_progress=lambda p: mark())
    )
    assert points.calls == 3
    assert points.per_call() <= 24, points.as_dict()
