"""Property-based checks of the inputs: any value of any type in any field is either taken
(as its declared type, within its stated range) or refused with a ValueError that names
the field; never another exception, never a value that fails later.

Examples are drawn deterministically (``derandomize``): the same cases every run."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from clipmesh.optim.config import FIELD_RULES, Config, Number
from clipmesh.scene import Scene, SceneObject
from clipmesh.targets import MAX_WEIGHT, Target

SETTINGS = settings(
    max_examples=300, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck)
)

#: Values of every kind a decoded JSON frame, a script or the panel could put in a field.
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.sampled_from(["auto", "cpu", "cuda:0", "linear", "ViT-B-32", "", "1", "nan"]),
)
ANY = st.one_of(
    SCALARS,
    st.lists(SCALARS, max_size=3),
    st.tuples(SCALARS, SCALARS),
    st.lists(st.tuples(SCALARS, SCALARS), max_size=2),
    st.dictionaries(st.text(max_size=3), SCALARS, max_size=2),
)
FIELDS = [f.name for f in dataclasses.fields(Config)]


def test_every_config_field_has_one_check():
    assert set(FIELD_RULES) | {"fov_deg", "distance", "clip_models"} == set(FIELDS)


@SETTINGS
@given(name=st.sampled_from(FIELDS), value=ANY)
def test_a_config_field_takes_a_value_of_its_type_and_range_or_names_itself(name, value):
    try:
        config = Config(**{name: value})
    except ValueError as error:
        assert str(error).startswith(name), str(error)
        return
    taken = getattr(config, name)
    rule = FIELD_RULES.get(name)
    if isinstance(rule, Number) and taken is not None:
        assert type(taken) is rule.kind and math.isfinite(taken)
        assert rule.low <= taken <= rule.high
    assert Config(**{name: taken}) == config  # what was taken is taken again, unchanged


@SETTINGS
@given(weight=ANY)
def test_a_target_weight_is_in_its_range_or_refused_by_name(weight):
    try:
        target = Target(text="a cube", weight=weight)
    except ValueError as error:
        assert "the weight must be" in str(error)
        return
    assert type(target.weight) is float and 0 < target.weight <= MAX_WEIGHT


IMAGES = st.one_of(
    ANY,
    st.sampled_from([np.zeros((4, 4, 3)), np.full((2, 2, 3), np.nan), np.ones((3, 3)), "a.png"]),
)


@SETTINGS
@given(text=ANY, image=IMAGES, label=ANY)
def test_a_target_is_a_text_or_an_image_or_refused_as_a_target(text, image, label):
    try:
        target = Target(text=text, image=image, label=label)
    except ValueError as error:
        assert str(error).startswith(("target", "image")), str(error)
        return
    assert (target.text is None) != (target.image is None)
    assert target.text is None or (isinstance(target.text, str) and target.text.strip())


@SETTINGS
@given(field=st.sampled_from(["objects", "prompt", "images", "negatives"]), value=ANY)
def test_a_scene_field_is_taken_or_refused_by_name(field, value):
    scene = dict(objects=[SceneObject("tet", **TETRAHEDRON)], prompt="a pyramid")
    try:
        Scene(**{**scene, field: value})
    except ValueError as error:
        assert any(word in str(error) for word in (field, "object", "prompt")), str(error)


TETRAHEDRON = dict(
    vertices=np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
    faces=np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]),
)
OBJECT_FIELDS = [f.name for f in dataclasses.fields(SceneObject) if f.name != "name"]
ARRAYS = st.one_of(
    ANY,
    st.integers(0, 3).flatmap(
        lambda rank: st.lists(st.integers(0, 5), min_size=rank, max_size=rank).flatmap(
            lambda shape: st.sampled_from([np.float64, np.int64, np.float32, bool]).map(
                lambda dtype: np.random.default_rng(len(shape)).normal(size=shape).astype(dtype)
            )
        )
    ),
    st.sampled_from([np.full((4, 3), np.nan), np.full((4, 3), 1e300), np.zeros((4, 3))]),
)


@settings(SETTINGS, max_examples=400)
@given(name=st.sampled_from(OBJECT_FIELDS), value=ARRAYS)
def test_a_scene_object_field_is_taken_or_refused_naming_the_object(name, value):
    try:
        obj = SceneObject("tet", **{**TETRAHEDRON, name: value})
        if not obj.frozen:  # a scene needs something to optimize
            Scene([obj], "a pyramid")
    except ValueError as error:
        assert str(error).startswith("object 'tet': "), str(error)
        return
    assert obj.vertices.dtype == np.float64 and np.isfinite(obj.vertices).all()


@pytest.mark.parametrize("value", [5, None, "", "x" * 10_000, ["a"]])
def test_a_scene_object_name_must_be_a_short_string(value):
    with pytest.raises(ValueError, match="name"):
        SceneObject(value, **TETRAHEDRON)


# --------------------------------------------------------------------------------------------
# The start message, through the real worker (in-process): run, or refused as input


@pytest.fixture(scope="module")
def tiny_start(tmp_path_factory):
    """start_message(**changes) -> one start frame on the tiny CLIP, 2 iterations."""
    from test_worker import start_message
    from tiny_clip import write_tiny_model_dir

    from clipmesh.protocol import encode

    model = write_tiny_model_dir(tmp_path_factory.mktemp("tiny-clip"))

    def frame(**changes) -> bytes:
        base = {"config.clip_models": [[model, None]], "config.iterations": 2}
        return encode("start", *start_message(**{**base, **changes}))

    return frame


START_PATHS = [
    *(f"config.{name}" for name in ("batch", "seed", "device", "lr", "fov_deg", "level")),
    "prompt", "preset", "streaming.every", "streaming.maps_res", "images", "negatives",
    "objects.0.name", "objects.0.transform", "objects.0.trainable", "objects.0.level",
    "objects.0.prompt", "objects.0.images", "objects.1.transform", "0.vertices", "1.albedo",
]  # fmt: skip
#: JSON values (what a decoded header can hold) and arrays of any shape and dtype.
WIRE = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=False),
    st.text(max_size=6), st.lists(st.integers(-3, 3), max_size=4),
    st.lists(st.lists(st.floats(-1e9, 1e9), min_size=4, max_size=4), min_size=4, max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)  # fmt: skip


#: Values that some of the fields take, so that some examples run.
PLAUSIBLE = st.sampled_from(
    [1, 2, 3, 0.5, 0.01, "cpu", "a red cube", "draft", "Cube", [], ["texture"], [30.0, 60.0],
     np.eye(4).tolist(), np.diag([3.0, 3.0, 3.0, 1.0]).tolist()]
)  # fmt: skip


@settings(SETTINGS, max_examples=80)
@given(path=st.sampled_from(START_PATHS), value=st.one_of(PLAUSIBLE, PLAUSIBLE, WIRE, ARRAYS))
def test_any_start_field_runs_or_is_an_input_error(tiny_start, path, value):
    from test_worker_robustness import run_bytes

    from clipmesh.protocol import ProtocolError
    from clipmesh.worker.run import EXIT_DONE, EXIT_INPUT

    if not path[0].isdigit() and isinstance(value, np.ndarray):
        value = value.tolist()
    try:
        frame = tiny_start(**{path: value})
    except ProtocolError:  # what the encoder refuses to write (an array slot holding a list)
        assume(False)
    code, sent = run_bytes(frame)
    kinds = [m.type for m in sent]
    event("ran" if code == EXIT_DONE else "refused")
    if code == EXIT_DONE:
        assert kinds[-1] == "done" and "error" not in kinds
    else:
        assert code == EXIT_INPUT, [m.fields for m in sent if m.type == "error"]
        assert sent[-1].type == "error" and sent[-1].fields["kind"] == "input"
