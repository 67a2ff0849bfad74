"""Model cards: the sections every card has, the releaser's notes placed under their sections, and
the shipped cards in that shape."""

import pathlib

import pytest

from ctxpose_jax.io import model_cards

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_notes_go_under_their_sections_and_an_unknown_heading_is_refused():
    notes = "Only tiny scenes.\n\n## Intended use\n\nTests.\n\n## Licences\n\nThe models: CC BY-SA.\n"
    sections = model_cards.notes_sections(notes)
    assert sections == {"Limitations": ["Only tiny scenes."], "Intended use": ["Tests."],
                        "Licences": ["The models: CC BY-SA."]}  # fmt: skip
    with pytest.raises(ValueError, match=r"my_notes.md: unknown card section '## Results'"):
        model_cards.notes_sections("## Results\n\n1 %\n", "my_notes.md")
    card = model_cards._assemble("name", "intro", {"Licences": ["MIT."]}, sections)
    assert [line[3:] for line in card.splitlines() if line.startswith("## ")] == list(model_cards.CARD_SECTIONS)
    assert "## Licences\n\nMIT.\n\nThe models: CC BY-SA.\n" in card
    assert "## Citation\n\nNot stated by the releaser.\n" in card


@pytest.mark.parametrize("card", sorted((ROOT / "models").glob("*/MODEL_CARD.md")), ids=lambda p: p.parent.name)
def test_shipped_cards_have_every_section(card):
    text = card.read_text()
    assert [line[3:] for line in text.splitlines() if line.startswith("## ")] == list(model_cards.CARD_SECTIONS)
    assert "Not stated by the releaser." not in text
    assert "workdir/" not in text  # no path of the machine it was released on
