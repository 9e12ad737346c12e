"""Property-based tests of bad input: any scene text and any --set either loads into a
valid scene or raises SceneError naming the key; the CLI exits non-zero and writes no file."""

import math
import re
import tomllib

import tomli_w
import pytest
from hypothesis import HealthCheck, example, given, settings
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
@example(text="\r")
def test_arbitrary_text_is_valid_toml_or_a_scene_error(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("t") / "t.toml"
    path.write_text(text)
    try:  # as the loader reads it: text mode, so a lone '\r' is a newline
        tomllib.loads(path.read_text(encoding="utf-8"))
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


class _Reached(BaseException):
    """Raised where computation would start: the arguments passed every check."""


FRAGMENTS = st.sampled_from([
    "run", "plot", "sweep", "info", "keys", "--resume", "-o", "out.h5", "x.h5", "text.h5",
    "missing.h5", "s.toml", "bad.toml", "c.png", "--set", "grid.n=2", "grid.n=abc",
    "loading.duration=0.001", "effects.vibration.rho=1e-3", "solver.rtol=1e-7", "--vary",
    "grid.n=1,2", "initial.chi=0.18,0.2", "grid.n=3,3", "--workers", "0", "1", "--times",
    "abc", "0.001", "--force", "--quiet", "--plot", "--compare", "--wall-limit", "-1", "0.5",
    "--baseline", "--zip", "--scheduler", "tcp://nowhere", "--allow-large", "--case-wall-time",
    "", "=", "--set=grid.n=4", "-x"])


@pytest.fixture(scope="module")
def complete_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("cf")
    (d / "s.toml").write_text("[loading]\nduration = 0.002\n[grid]\nn = 2\n")
    return stzfield.run(d / "s.toml", d / "x.h5", progress=False)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(argv=st.lists(FRAGMENTS, min_size=1, max_size=7))
@example(argv=["info", "run", "-1"])  # argparse takes "-1" as a file name
def test_cli_fuzz_one_line_no_traceback_nothing_changed(tmp_path_factory, complete_file,
                                                         monkeypatch, capsys, argv):
    """Random command lines of run, plot, sweep, info and --resume: either every check
    passes (the stub where computation would start is reached) or one line, exit 2 (or
    0 for keys/info/--help), no traceback, and no file created or changed."""
    import os
    import shutil

    from stzfield import plots, runner, sweep

    d = tmp_path_factory.mktemp("fz")
    (d / "s.toml").write_text("[loading]\nduration = 0.002\n[grid]\nn = 2\n")
    (d / "bad.toml").write_text("[loading\n")
    (d / "text.h5").write_text("not hdf5")
    shutil.copy(complete_file, d / "x.h5")

    def reached(*a, **k):
        raise _Reached

    monkeypatch.setattr(runner, "_solve", reached)
    monkeypatch.setattr(sweep, "_submit", reached)
    monkeypatch.setattr(plots, "plot_run", reached)
    monkeypatch.setattr(plots, "plot_compare", reached)
    monkeypatch.chdir(d)
    before = {p: (d / p).read_bytes() for p in os.listdir(d) if (d / p).is_file()}
    capsys.readouterr()
    try:
        rc = main(argv)
    except _Reached:
        return
    except SystemExit as e:  # --help, --version
        assert e.code == 0
        return
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert rc in (0, 2), (argv, rc, err)
    if rc == 2:
        lines = err.strip().splitlines()  # info: one line per bad file it was given
        # argparse takes "-1" or "-.5" as a positional (a file name), like any non-option
        files = ([a for a in argv[1:] if not a.startswith("-") or re.fullmatch(r"-\d+|-\d*\.\d+", a)]
                 if argv[0] == "info" else [])
        assert 1 <= len(lines) <= max(1, len(files)), err
        assert all(line.startswith("stzfield") for line in lines), err
        after = {p: (d / p).read_bytes() for p in os.listdir(d) if (d / p).is_file()}
        assert after == before and not (d / "output").exists(), argv
