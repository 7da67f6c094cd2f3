"""The torch devices present on this machine, for tests that run the same code on each."""

import torch


def available_devices() -> list[str]:
    """ "cpu", then "cuda" and "mps" where torch sees them."""
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices.append("cuda")
    if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        devices.append("mps")
    return devices
