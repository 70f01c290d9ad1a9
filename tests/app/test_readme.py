"""The README's configuration table names every setting the service reads."""

from pathlib import Path

from app.config import Settings

README = Path(__file__).resolve().parents[2] / "README.md"


def test_every_setting_is_documented() -> None:
    text = README.read_text()
    missing = [
        f"NAVLOC_{name.upper()}"
        for name in Settings.model_fields
        if f"`NAVLOC_{name.upper()}`" not in text
    ]
    assert missing == []


def test_readme_gives_the_two_setup_commands() -> None:
    text = README.read_text()
    assert "make demo" in text
    assert "make test" in text
