"""Property-based tests of bad input: any scene text and any --set either loads into a
valid scene or raises SceneError naming the key; the CLI exits non-zero and writes no file."""

import math
import tomllib

import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import stzfield
from stzfield.cli import main
from stzfield.scene import KEYS, SCHEMA, SceneError, load_scene, parse_set

KEY_NAMES = [k.name for k in KEYS]
values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.booleans(),
    st.text(max_size=8), st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=3),
    st.lists(st.lists(st.floats(-1, 1), min_size=2, max_size=2), max_size=3))
names = st.one_of(st.sampled_from(KEY_NAMES), st.text("abcdefghij._", min_size=1, max_size=20))


def nested(pairs):
    out = {}
    for key, value in pairs:
        *path, leaf = key.split(".")
        d = out
        try:
            for part in path:
                d = d.setdefault(part, {})
            if isinstance(d, dict):
                d[leaf] = value
        except AttributeError:
            pass
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pairs=st.lists(st.tuples(names, values), max_size=4))
def test_scene_files_load_or_name_the_key(tmp_path_factory, pairs):
    data = nested(pairs)
    path = tmp_path_factory.mktemp("s") / "s.toml"
    try:
        path.write_text(tomli_w.dumps(data))
    except (TypeError, ValueError):
        return  # not representable as TOML: nothing a user could write
    try:
        scene = load_scene(path)
    except SceneError as err:
        msg = str(err)
        assert "scene key" in msg or "unknown scene key" in msg or "initial profile" in msg
        return
    for key, value in scene.items():  # what loaded is valid
        k = SCHEMA[key]
        if k.kind is float:
            assert math.isfinite(value)
        if k.check is not None:
            assert k.check(value)


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(KEY_NAMES), text=st.text(max_size=12))
def test_set_values_load_or_name_the_key(key, text):
    try:
        scene = stzfield.make_scene(overrides=[parse_set(f"{key}={text}")])
    except SceneError as err:
        assert key in str(err) or "profile" in str(err) or "needs" in str(err)
        return
    assert key in scene


@settings(max_examples=60, deadline=None)
@given(text=st.text(max_size=60))
def test_arbitrary_text_is_valid_toml_or_a_scene_error(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("t") / "t.toml"
    path.write_text(text)
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        try:
            load_scene(path)
        except SceneError as err:
            assert "not valid TOML" in str(err)
        else:
            raise AssertionError("invalid TOML accepted")


@settings(max_examples=25, deadline=None)
@given(key=st.sampled_from(["loading.h", "loading.p", "grid.n", "solver.rtol", "loading.duration",
                            "initial.chi", "effects.vibration.rho"]),
       value=st.sampled_from(["0", "-1", "nan", "inf", "-inf", "1e300", "'x'", "true", "[]"]))
def test_cli_rejects_bad_values_without_writing(tmp_path_factory, key, value):
    out = tmp_path_factory.mktemp("c") / "o.h5"
    try:
        stzfield.make_scene(overrides=[parse_set(f"{key}={value}")])
        return  # a valid value (for example a huge duration): not this test's business
    except SceneError:
        pass
    assert main(["run", "--quiet", "-o", str(out), "--set", f"{key}={value}"]) == 2
    assert not out.exists()
