"""The README cannot rot: its generated parts equal the code's output."""

from pathlib import Path

from pumhil.config import docgen

ROOT = Path(__file__).resolve().parents[2]


def test_readme_config_reference_matches_the_schema():
    readme = (ROOT / "README.md").read_text()
    assert docgen.readme_section(readme) == docgen.config_reference(), \
        "README's configuration reference is stale: run python -m pumhil.config.docgen update-readme"


def test_readme_starts_with_the_two_fresh_machine_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    block = lines[lines.index("```") + 1: lines.index("```") + 3]
    assert block[0].startswith("pip install -e . && pumhil run ") and "--sim" in block[0]
    assert block[1] == "pip install -e '.[test]' && python3 -m pytest"
    ci = (ROOT / ".ci" / "run").read_text()
    # the README's command as it is (``step`` runs it and keeps its exit code for the end)
    assert {"python3 -m pytest", "step python3 -m pytest"} & set(ci.splitlines()) and "pip install" in ci


def test_every_row_around_the_loop_names_a_test_that_exists():
    """docs/reliability.md "Around the loop": each row's test is a real test function."""
    import re

    root = Path(__file__).resolve().parents[2]
    doc = (root / "docs/reliability.md").read_text()
    section = doc.split("## Around the loop", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("| ") and "`test_" in ln]
    assert len(rows) >= 15
    for row in rows:
        for ref in re.findall(r"`(test_\w+\.py)(?:::(\w+))?`", row):
            found = sorted((root / "tests/pumhil").rglob(ref[0]))
            assert len(found) == 1, ref
            path = found[0]
            if ref[1]:
                assert re.search(rf"^def {ref[1]}\(", path.read_text(), re.M), ref
