"""docs/api.md is what scripts/api_docs.py generates from the code (so it stays true)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_api_page_is_up_to_date(load_script):
    api = load_script("api_docs")
    text = api.render()
    assert (REPO / "docs" / "api.md").read_text() == text, "docs/api.md is out of date: run python scripts/api_docs.py"


def test_api_page_lists_the_public_names_with_their_docs(load_script):
    api = load_script("api_docs")
    text = api.render()
    import cupjax

    for name in ("LocalLinearCup", "ControllerParams", "run_tilt", "TiltConfig", "configure"):
        assert f"`{name}" in text, name
        assert getattr(cupjax, name).__doc__.split("\n")[0].strip()[:20] in text
    assert "## `cupjax.core.cup`" in text and "cupjax.cli" not in text.replace("`cupjax <verb> --help`", "")
