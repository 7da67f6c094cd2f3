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
# The panel's camera fields and the engine Config's (min, max) ranges they stand for.
FRAMING = {"camera_distance": "distance", "camera_fov": "fov_deg"}


def _shown(settings) -> dict:
    """The schedule, camera and model fields as the engine names them."""
    shown = {f: getattr(settings, f) for f in FIELDS}
    shown.update({field: tuple(getattr(settings, name)) for name, field in FRAMING.items()})
    shown["clip_models"] = ((settings.clip_model, settings.clip_tag or None),)
    return shown


def _expected(values: dict) -> dict:
    expected = {f: values[f] for f in FIELDS}
    expected.update({field: pytest.approx(tuple(values[field])) for field in FRAMING.values()})
    expected["clip_models"] = tuple(tuple(m) for m in values["clip_models"][:1])
    return expected


def test_defaults_are_the_draft_preset(settings):
    assert settings.preset == "draft"
    assert _shown(settings) == _expected(_preset("draft"))
    assert (settings.clip_model, settings.clip_tag) == ("ViT-B-32", "openai")
    assert settings.prior_weight == pytest.approx(_preset("paper")["prior_weight"])


def test_every_engine_preset_is_offered(settings):
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    items = settings.bl_rna.properties["preset"].enum_items
    assert sorted(item.identifier for item in items) == sorted(config.PRESETS)
    assert "no download" in items["offline"].description


@pytest.mark.parametrize("name", ["paper", "standard", "draft", "offline"])
def test_choosing_a_preset_fills_in_the_schedule_and_cameras(settings, name):
    settings.preset = "offline" if name != "offline" else "standard"
    settings.iterations = 7
    settings.camera_distance, settings.camera_fov = (1.5, 2.0), (10.0, 20.0)
    settings.preset = name
    assert _shown(settings) == _expected(_preset(name))


def test_the_offline_preset_runs_the_shipped_model_at_its_framing(settings, extension):
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    settings.preset = "offline"
    name, overrides = scene_objects.config_overrides(settings)
    built = config.preset(name, **overrides)
    reference = config.preset("offline")
    assert built.clip_models == (("offline-shapes", None),)
    assert built.distance == pytest.approx(reference.distance)
    assert built.fov_deg == pytest.approx(reference.fov_deg)
    assert (built.iterations, built.batch, built.render_res, built.lr) == (
        reference.iterations,
        reference.batch,
        reference.render_res,
        reference.lr,
    )


def test_start_config_is_a_valid_engine_config(settings, extension):
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    settings.preset = "standard"
    settings.iterations = 123
    settings.clip_model, settings.clip_tag = "ViT-L-14", ""
    name, overrides = scene_objects.config_overrides(settings)
    built = config.preset(name, **overrides)
    assert built.iterations == 123 and built.level == _preset("standard")["level"]
    assert built.clip_models == (("ViT-L-14", None),)
    assert built.prior_weight == 0.0  # the prior is off until switched on
    settings.use_prior, settings.prior_checkpoint = True, "/tmp/prior.pt"
    name, overrides = scene_objects.config_overrides(settings)
    built = config.preset(name, **overrides)
    assert built.prior_weight == pytest.approx(0.33) and built.prior_checkpoint == "/tmp/prior.pt"


def test_the_paper_preset_switches_the_published_prior_on(settings, extension):
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    settings.preset = "paper"
    assert settings.use_prior and settings.prior_checkpoint == ""
    name, overrides = scene_objects.config_overrides(settings)
    built = config.preset(name, **overrides)
    # An empty Prior Weights field is the published prior, by name, at the reference's weight.
    assert built.prior_checkpoint == "paper" and built.prior_weight == pytest.approx(0.33)
    settings.preset = "draft"
    assert not settings.use_prior
    name, overrides = scene_objects.config_overrides(settings)
    assert config.preset(name, **overrides).prior_weight == 0.0


def _built(scene_objects, config, settings):
    """The engine Config the panel's settings start."""
    name, overrides = scene_objects.config_overrides(settings)
    return config.preset(name, **overrides)


def test_the_guidance_section_chooses_the_method_model_and_scale(settings, extension):
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    settings.preset = "standard"
    built = _built(scene_objects, config, settings)
    assert (built.guidance, built.diffusion_model, built.guidance_scale) == ("clip", "sd-1.5", 100)
    settings.guidance, settings.guidance_scale = "clip+sds", 7.5
    settings.diffusion_model = "  stabilityai/stable-diffusion-2-1-base "
    built = _built(scene_objects, config, settings)
    assert built.uses_clip and built.uses_sds and built.guidance_scale == 7.5
    assert built.diffusion_model == "stabilityai/stable-diffusion-2-1-base"
    settings.guidance, settings.diffusion_model = "sds", "/models/sd"
    built = _built(scene_objects, config, settings)
    assert not built.uses_clip and built.diffusion_model == "/models/sd"
    settings.preset = "draft"  # a preset sets the method back to its own
    assert settings.guidance == "clip" and settings.guidance_scale == 100


def test_start_config_carries_the_camera_framing(settings, extension):
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    settings.camera_distance, settings.camera_fov = (2.5, 4.0), (20.0, 45.0)
    name, overrides = scene_objects.config_overrides(settings)
    assert overrides["distance"] == [2.5, 4.0] and overrides["fov_deg"] == [20.0, 45.0]
    built = config.preset(name, **overrides)
    assert built.distance == (2.5, 4.0) and built.fov_deg == (20.0, 45.0)
    settings.camera_distance = (6.0, 3.0)  # typed the wrong way round: still a (min, max) range
    assert scene_objects.config_overrides(settings)[1]["distance"] == [3.0, 6.0]


class _Layout:
    """Records what a panel's draw puts on it (the bpy module has no window to draw in): the
    properties (``template_ID`` among them) in ``shown``, the buttons in ``operators``."""

    def __init__(self, shown: list, operators: list | None = None):
        self.shown = shown
        self.operators = [] if operators is None else operators

    def prop(self, data, name, **options):
        self.shown.append((data, name, options.get("index", -1)))

    def template_ID(self, data, name, **options):  # Blender's name
        self.shown.append((data, name, -1))

    def operator(self, idname, **_options):
        button = SimpleNamespace(idname=idname)
        self.operators.append(button)
        return button

    def _child(self, *_args, **_options):
        return _Layout(self.shown, self.operators)

    column = row = box = split = _child

    def __getattr__(self, _name):  # labels, separators, progress: not recorded
        return lambda *args, **options: None


def test_the_settings_panel_shows_the_schedule_and_camera_fields(bpy, settings, extension):
    panel = importlib.import_module(EXT_NAME + ".clipmesh_addon.ui.panel")
    shown: list = []
    panel.CLIPMESH_PT_settings.draw(SimpleNamespace(layout=_Layout(shown)), bpy.context)
    assert all(data == settings for data, _, _ in shown)
    names = [(name, index) for _, name, index in shown]
    assert all(name in settings.bl_rna.properties for name, _ in names)
    for name in (*FIELDS, "preset", "alpha"):
        assert (name, -1) in names
    for name in FRAMING:
        assert (name, 0) in names and (name, 1) in names


def _buttons(operators, idname):
    return [(op.owner, op.kind, getattr(op, "index", None)) for op in operators
            if op.idname == idname]  # fmt: skip


def test_the_panels_show_the_scene_and_object_images_and_negatives(bpy, settings, extension):
    """The scene's and each selected object's negative prompts and image rows are drawn, each
    row with its image, weight, direction and a remove button that names its owner and row."""
    panel = importlib.import_module(EXT_NAME + ".clipmesh_addon.ui.panel")
    settings.image_targets.add()
    settings.image_targets.add()
    settings.negative_prompts.add()
    bpy.ops.clipmesh.add_template()
    ball = bpy.context.view_layer.objects.active
    ball.name = "Ball"
    ball.clipmesh.image_targets.add()

    shown, operators = [], []
    panel.CLIPMESH_PT_main.draw(SimpleNamespace(layout=_Layout(shown, operators)), bpy.context)
    drawn = [(data, name) for data, name, _ in shown]
    for name in ("prompt", "negative_prompt", "negative_weight"):
        assert (settings, name) in drawn
    for row in settings.image_targets:
        assert all((row, name) in drawn for name in ("image", "weight", "negative"))
    row = settings.negative_prompts[0]
    assert (row, "text") in drawn and (row, "weight") in drawn
    assert _buttons(operators, "clipmesh.target_remove") == [
        ("", "NEGATIVE_PROMPT", 0), ("", "IMAGE", 0), ("", "IMAGE", 1)
    ]  # fmt: skip
    assert _buttons(operators, "clipmesh.target_add") == [
        ("", "NEGATIVE_PROMPT", None), ("", "IMAGE", None)
    ]  # fmt: skip

    shown, operators = [], []
    panel.CLIPMESH_PT_objects.draw(SimpleNamespace(layout=_Layout(shown, operators)), bpy.context)
    drawn = [(data, name) for data, name, _ in shown]
    props = ball.clipmesh
    assert (props, "negative_prompt") in drawn and (props, "negative_weight") in drawn
    assert (props.image_targets[0], "image") in drawn
    assert _buttons(operators, "clipmesh.target_remove") == [("Ball", "IMAGE", 0)]
    assert ("Ball", "IMAGE", None) in _buttons(operators, "clipmesh.target_add")
    for data, name in drawn:  # every name drawn is a property of what it is drawn from
        assert name in data.bl_rna.properties


def test_progress_text(extension):
    progress = importlib.import_module(EXT_NAME + ".clipmesh_addon.ui.progress")
    status = SimpleNamespace(
        state="running", iteration=120, iterations=300, loss=-0.3124, eta_s=65.4
    )
    assert progress.progress_text(status) == "120 / 300 · loss -0.312 · 1:05 left"
    status.eta_s, status.loss = 3725.0, None
    assert progress.progress_text(status) == "120 / 300 · 1:02:05 left"
    assert "Starting" in progress.progress_text(SimpleNamespace(state="starting"))
