"""docs/eye_in_hand.md is rendered from the committed JSON files by their evaluations' own sections."""

import os

from durablevs.experiments.eye_in_hand_doc import EYE_IN_HAND_FILES, PAGE, page

DOCS = os.path.join(os.path.dirname(__file__), "..", "..", "docs")


def test_committed_page_is_the_rendering_of_the_committed_json():
    text = page(DOCS)
    for name, title, _ in EYE_IN_HAND_FILES:
        if os.path.exists(os.path.join(DOCS, name)):
            assert title in text and f"(from `docs/{name}`)" in text
    with open(os.path.join(DOCS, PAGE)) as f:
        assert f.read() == text, "docs/eye_in_hand.md is stale: run python -m durablevs.experiments.eye_in_hand_doc"


def test_missing_files_are_left_out(tmp_path):
    text = page(str(tmp_path))
    assert text.startswith("# Eye-in-hand") and "(from `docs/" not in text
