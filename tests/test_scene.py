"""Scene validation: bad input is rejected before compute with a clear message."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stzfield.cli import main
from stzfield.scene import KEYS, SCHEMA, SceneError, load_scene, make_scene, parse_set


def test_defaults_fill_every_key_and_roundtrip(tmp_path):
    s = make_scene()
    assert set(s) == set(SCHEMA)
    f = tmp_path / "s.toml"
    f.write_text(s.to_toml())
    assert dict(load_scene(f)) == dict(s)


def test_every_key_has_unit_and_help():
    for k in KEYS:
        assert k.unit and k.help and k.allowed


@pytest.mark.parametrize("key,value,words", [
    ("loading.p", -1.0, ["loading.p", "-1.0", "from 1000 to 1e+10", "Pa"]),
    ("loading.h", 0.0, ["loading.h", "from 1e-06 to 1", "m"]),
    ("loading.v", math.nan, ["loading.v", "nan", "finite"]),
    ("loading.duration", math.inf, ["loading.duration", "inf"]),
    ("grid.n", 0, ["grid.n", "integer from 1"]),
    ("grid.n", 2.5, ["grid.n", "2.5", "integer"]),
    ("grid.n", True, ["grid.n", "True"]),
    ("initial.chi", "0.18", ["initial.chi", "'0.18'", "number"]),
    ("effects.vibration.rho", -1e-3, ["effects.vibration.rho", "from 0 to 1"]),
    ("effects.vibration.enabled", 1, ["effects.vibration.enabled", "true or false"]),
    ("solver.rtol", 1.0, ["solver.rtol", "1e-13 to 0.01"]),
    ("solver.method", "euler", ["solver.method", "'euler'", "rodas4"]),
    ("material.G", -5.0, ["material.G", "Pa"]),
])
def test_bad_values_name_key_value_and_allowed(key, value, words):
    with pytest.raises(SceneError) as err:
        make_scene(overrides=[(key, value)])
    for w in words:
        assert w in str(err.value)


def test_unknown_keys_and_sections():
    with pytest.raises(SceneError, match="unknown scene key 'grid.m'.*grid.n"):
        make_scene({"grid": {"m": 3}})
    with pytest.raises(SceneError, match="unknown scene key 'physics.x'.*sections"):
        make_scene({"physics": {"x": 1}})
    with pytest.raises(SceneError, match="chi_hatA"):
        make_scene({"material": {"chi_hatA": 0.29}})


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(SceneError, match="cannot read"):
        load_scene(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[loading\nv = 1")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(bad)


def test_a_byte_order_mark_from_an_editor_is_not_part_of_the_scene(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[loading]\nv = 0.5\n")
    assert load_scene(path)["loading.v"] == 0.5


def test_set_parsing():
    assert parse_set("grid.n=64") == ("grid.n", 64)
    assert parse_set("solver.method = radau") == ("solver.method", "radau")
    assert parse_set("effects.vibration.enabled=true") == ("effects.vibration.enabled", True)
    with pytest.raises(SceneError):
        parse_set("grid.n")


@settings(max_examples=60, deadline=None)
@given(key=st.sampled_from([k.name for k in KEYS if k.kind is float]),
       value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                       st.booleans(), st.none().map(lambda _: [1])))
def test_fuzz_float_keys_accept_only_valid(key, value):
    k = SCHEMA[key]
    valid = isinstance(value, float) and math.isfinite(value) and (k.check is None or k.check(value))
    if valid and key in ("material.chi_hat0", "material.chi_hatA"):  # χ̂_A > χ̂0 as well
        hat = {"material.chi_hat0": 0.3, "material.chi_hatA": 0.33, key: value}
        valid = hat["material.chi_hatA"] > hat["material.chi_hat0"]
    used = k.used_when is None or k.used_when[0](make_scene()) or value == k.default
    if valid and (not used or (key == "output.dt" and value > make_scene()["loading.duration"])):
        valid = False  # a key set where the default scene does not use it; a dt beyond the end
    if valid:
        assert make_scene(overrides=[(key, value)])[key] == value
    else:
        with pytest.raises(SceneError, match=key.replace(".", r"\.")):
            make_scene(overrides=[(key, value)])


def test_cli_bad_input_exits_nonzero_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "o.h5"
    assert main(["run", "--quiet", "-o", str(out), "--set", "loading.p=-3"]) == 2
    assert "loading.p" in capsys.readouterr().err
    assert not out.exists()
