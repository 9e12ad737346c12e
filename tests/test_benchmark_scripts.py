"""The benchmark scripts' own files: a cache cut by a kill resumes, bad input stops in one line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def cache_class(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    from band_moving_mesh import Cache

    return Cache


def test_cache_drops_a_last_line_cut_by_a_kill(cache_class, tmp_path, capsys):
    path = tmp_path / "c.jsonl"
    good = json.dumps({"job": [1, 2], "result": {"a": 1}}) + "\n"
    path.write_text(good + '{"job": [3, 4], "res')
    cache = cache_class(path)
    assert cache.get((1, 2)) == {"a": 1} and cache.get((3, 4)) is None
    assert path.read_text() == good
    assert "cut off" in capsys.readouterr().err
    cache.put((3, 4), {"b": 2})
    assert cache_class(path).rows == {"[1, 2]": {"a": 1}, "[3, 4]": {"b": 2}}


def test_cache_mends_a_last_row_without_its_newline_and_reads_crlf(cache_class, tmp_path):
    path = tmp_path / "c.jsonl"
    rows = [json.dumps({"job": [k], "result": k}) for k in range(3)]
    path.write_bytes(("\r\n".join(rows[:2]) + "\r\n" + rows[2]).encode())
    assert len(cache_class(path).rows) == 3
    cache_class(path).put((3,), 3)
    assert len(cache_class(path).rows) == 4
    path.write_bytes(("\r\n".join(rows) + "\r\n" + '{"job": [9], "res').encode())
    assert len(cache_class(path).rows) == 3
    assert len(cache_class(path).rows) == 3  # a second load loses nothing
    assert path.read_bytes() == ("\r\n".join(rows) + "\r\n").encode()


@pytest.mark.parametrize("text", ["garbage\n" + json.dumps({"job": [1], "result": 1}) + "\n",
                                  json.dumps({"job": [1], "result": 1}) + "\nnot json\n",
                                  json.dumps({"nojob": 1}) + "\n",
                                  '{"something": "else"}',
                                  json.dumps({"job": [1], "result": 1}) + '\n{"other": 1'])
def test_cache_refuses_a_damaged_or_foreign_file(cache_class, tmp_path, text):
    path = tmp_path / "c.jsonl"
    path.write_text(text)
    with pytest.raises(SystemExit):
        cache_class(path)
    assert path.read_text() == text


@pytest.mark.parametrize("args, says", [
    (["band_convergence.py", "--scenes", "nosuch"], "has no ladder"),
    (["band_convergence.py", "--set", "effects.diffusion.D0=-1"], "effects.diffusion.D0"),
    (["rejections.py", "--scenes", "shear_band_seeded:0"], "grid.n"),
    (["rejections.py", "--scenes", "paper_fig4_vibrated", "--out", "/nonexistent/r.md"],
     "does not exist"),
    (["band_convergence.py", "--set", "grid.n=5"], "set that key themselves"),
    (["band_convergence.py", "--set", "grid.refine_factor=4"], "set that key themselves"),
    (["moving_figures.py", "--scene", "lab_velocity_step", "--out", "."],
     "loading"),
    (["moving_figures.py", "--samples", "1", "--out", "."], "--samples"),
    (["moving_figures.py", "--out", "/nonexistent/img"], "no such folder"),
    (["moving_estimate.py", "--n", "1,x"], "--n"),
    (["moving_estimate.py", "--n", "1"], "--n"),
    (["moving_estimate.py", "--rtol", "2"], "solver.rtol"),
    (["moving_vs_uniform.py", "--moving", "0"], "--moving"),
    (["moving_vs_uniform.py", "--set", "solver.method=radau"], "solver.method"),
    (["moving_vs_uniform.py", "--out", "/nonexistent/v.md"], "folder does not exist"),
    (["moving_estimate.py", "--out", "/nonexistent/e.md"], "folder does not exist"),
])
def test_scripts_refuse_bad_input_in_one_line(tmp_path, args, says):
    runs = ["--runs", str(tmp_path / "runs")] if args[0] == "band_convergence.py" else []
    p = subprocess.run([sys.executable, str(BENCH / args[0]), *args[1:], *runs],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode != 0
    assert says in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert list(tmp_path.iterdir()) == []


def test_band_convergence_refuses_a_foreign_results_file(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "results.json").write_text('{"something": "else"}')
    p = subprocess.run([sys.executable, str(BENCH / "band_convergence.py"), "--runs", str(runs),
                        "--out", str(tmp_path / "t.md")], capture_output=True, text=True)
    assert p.returncode != 0 and "not a results file" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["runs"]
    assert (runs / "results.json").read_text() == '{"something": "else"}'


def test_band_convergence_keeps_a_study_with_other_set_values_apart(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    text = json.dumps({"results": [{"scene": "shear_band_seeded", "overrides": ["x.y=1"]}],
                       "check": {}})
    (runs / "results.json").write_text(text)
    for extra in ([], ["--report-only"]):
        p = subprocess.run([sys.executable, str(BENCH / "band_convergence.py"), "--runs",
                            str(runs), "--out", str(tmp_path / "t.md"), *extra],
                           capture_output=True, text=True)
        assert p.returncode != 0 and "other --set values" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["runs"]
    assert (runs / "results.json").read_text() == text
