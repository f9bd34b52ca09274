"""The docs: the site builds with ``mkdocs build --strict`` (a broken link or a missing page fails), the
generated reference pages equal what the code writes, and the README front page stays short."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def test_the_reference_pages_are_those_the_code_writes() -> None:
    from laif import reference

    stale = [
        str(path.relative_to(ROOT))
        for path, text in reference.pages().items()
        if not path.is_file() or path.read_text(encoding="utf-8") != text
    ]
    assert not stale, f"{', '.join(stale)} differ from the code: run `python -m laif.reference` and commit the result"


def test_the_reference_pages_hold_no_machine_specific_text() -> None:
    for path in (ROOT / "docs" / "reference").glob("*.md"):
        text = path.read_text(encoding="utf-8")
        assert str(ROOT) not in text and str(Path.home()) not in text, path
        assert " object at 0x" not in text, path


def test_every_command_and_settings_section_is_in_the_reference() -> None:
    from laif import cli

    cli_page = (ROOT / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    for name in cli.COMMANDS:
        assert f"## `laif {name}`" in cli_page, name
    settings_page = (ROOT / "docs" / "reference" / "settings.md").read_text(encoding="utf-8")
    for section in (
        "[model]",
        "[camera_model]",
        "[end]",
        "[phase]",
        "[limits]",
        "[loop]",
        "[control]",
        '[source] type = "zed"',
        '[backend] type = "ur_rtde"',
        "[scene]",
        "[[service]]",
    ):
        assert f"`{section}`" in settings_page, section


def test_the_front_page_is_at_most_200_lines() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; move detail into docs/"
