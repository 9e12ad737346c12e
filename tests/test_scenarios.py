"""Every shipped scene file is valid (and its initial profile too)."""

from pathlib import Path

import pytest

import stzfield
from stzfield.profiles import initial_chi

SCENES = sorted((Path(__file__).resolve().parents[1] / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_shipped_scene_is_valid(path):
    scene = stzfield.load_scene(path)
    assert initial_chi(scene).min() > 0
