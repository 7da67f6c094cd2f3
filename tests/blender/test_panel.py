"""The panel's settings: defaults, presets, and how progress reads.

The panel's draw code needs a window, which the bpy module has not; what it shows comes from
the settings and ``progress_text``, tested here against the engine's presets (read from
clipmesh/optim/config.py, the one source of truth).
"""

import importlib
from types import SimpleNamespace

import pytest

EXT_NAME = "clipmesh_extension_panel_test"
REGISTER = True
pytestmark = pytest.mark.blender


@pytest.fixture
def settings(bpy, extension):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene.clipmesh


def _preset(name):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    return {**config.Config().to_dict(), **config.PRESETS[name]}


FIELDS = ("iterations", "batch", "render_res", "texture_res")


def test_defaults_are_the_draft_preset(settings):
    assert settings.preset == "draft"
    draft = _preset("draft")
    assert {f: getattr(settings, f) for f in FIELDS} == {f: draft[f] for f in FIELDS}
    assert (settings.clip_model, settings.clip_tag) == ("ViT-B-32", "openai")
    assert settings.prior_weight == pytest.approx(_preset("paper")["prior_weight"])


@pytest.mark.parametrize("name", ["paper", "standard", "draft"])
def test_choosing_a_preset_fills_in_the_schedule(settings, name):
    settings.preset = "paper" if name != "paper" else "standard"
    settings.iterations = 7
    settings.preset = name
    values = _preset(name)
    assert {f: getattr(settings, f) for f in FIELDS} == {f: values[f] for f in FIELDS}


def test_start_config_is_a_valid_engine_config(settings, extension):
    session = importlib.import_module(EXT_NAME + ".clipmesh_addon.session")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    settings.preset = "standard"
    settings.iterations = 123
    settings.clip_model, settings.clip_tag = "ViT-L-14", ""
    name, overrides = session.config_overrides(settings)
    built = config.preset(name, **overrides)
    assert built.iterations == 123 and built.level == _preset("standard")["level"]
    assert built.clip_models == (("ViT-L-14", None),)
    assert built.prior_weight == 0.0  # the prior is off until switched on
    settings.use_prior, settings.prior_checkpoint = True, "/tmp/prior.pt"
    name, overrides = session.config_overrides(settings)
    built = config.preset(name, **overrides)
    assert built.prior_weight == pytest.approx(0.33) and built.prior_checkpoint == "/tmp/prior.pt"


def test_progress_text(extension):
    progress = importlib.import_module(EXT_NAME + ".clipmesh_addon.ui.progress")
    status = SimpleNamespace(
        state="running", iteration=120, iterations=300, loss=-0.3124, eta_s=65.4
    )
    assert progress.progress_text(status) == "120 / 300 · loss -0.312 · 1:05 left"
    status.eta_s, status.loss = 3725.0, None
    assert progress.progress_text(status) == "120 / 300 · 1:02:05 left"
    assert "Starting" in progress.progress_text(SimpleNamespace(state="starting"))
