"""README.md and the docs pages it leads to: every relative link resolves to a file of the
repository, and README keeps the markers `python -m experiments.model_table` rewrites."""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# the pages whose links are checked: README and the docs pages written for it
PAGES = ["README.md"] + [f"docs/{n}.md" for n in ("models", "training", "data", "evaluation", "fidelity", "robotics", "speed",
                                                  "campaign", "noise_levels", "ratios")]
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def relative_links(text: str) -> list[str]:
    """Targets of the markdown links and images in ``text`` that point into the repository
    (no scheme, no pure #anchor), without their #anchor; links inside code blocks are skipped."""
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def test_link_parser_finds_relative_links_only():
    text = "![pic](docs/a.png) [x](docs/b.md#part) [web](https://x.org) [top](#here)\n```\n[no](c.md)\n```\n"
    assert relative_links(text) == ["docs/a.png", "docs/b.md"]


@pytest.mark.parametrize("page", PAGES)
def test_every_relative_link_resolves(page):
    path = REPO / page
    missing = []
    for t in relative_links(path.read_text()):
        target = path.parent / t
        if not target.exists():
            missing.append(t)
    assert not missing, f"{page}: links to missing files {missing}"


def test_readme_links_every_docs_page_it_moved_content_to():
    links = {Path(t).as_posix() for t in relative_links((REPO / "README.md").read_text())}
    for page in PAGES[1:]:
        assert page in links, f"README.md does not link {page}"


def test_readme_keeps_the_model_table_markers():
    from experiments.model_table import END_MARKER, START_MARKER

    text = (REPO / "README.md").read_text()
    assert text.count(START_MARKER) == 1 and text.count(END_MARKER) == 1
    assert text.index(START_MARKER) < text.index(END_MARKER)
