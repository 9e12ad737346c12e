"""The docs agree with the code: the key table is the schema's, every link resolves, and
the project stands alone (no reference to material outside the repository)."""

import re
from pathlib import Path

from stzfield.scene import schema_table

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "scenarios" / "README.md"]


def test_the_key_table_is_the_schema():
    text = (ROOT / "docs" / "scenes.md").read_text()
    table = text.split("<!-- /keys -->")[0].split("-->\n", 1)[1].strip()
    assert table == schema_table().strip()


def test_every_link_resolves():
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)", page.read_text()):
            if target.startswith(("http://", "https://", "mailto:")):
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links {target}"


def test_the_project_stands_alone():
    for path in [*PAGES, *(ROOT / "stzfield").rglob("*.py"), *(ROOT / "tests").rglob("*.py"),
                 *(ROOT / "scenarios").glob("*.toml")]:
        if path.name == "test_docs.py":
            continue
        text = path.read_text()
        assert "MODEL.md" not in text and "../shared" not in text, path
