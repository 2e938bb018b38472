"""The README's figures stay true (issue 11 item 14): the test count it states is the suite's."""
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_states_the_number_of_tests(request):
    opt = request.config.option
    files = {p.name for p in Path(__file__).parent.glob("test_*.py")}
    if getattr(opt, "keyword", "") or getattr(opt, "markexpr", "") or \
            {item.path.name for item in request.session.items} != files:
        pytest.skip("part of the suite ran: the count is checked when the whole suite runs")
    stated = re.search(r"`pytest` runs (\d+) tests", README.read_text())
    assert stated, "README: the set-up section says how many tests `pytest` runs"
    assert int(stated.group(1)) == len(request.session.items), \
        f"README says {stated.group(1)} tests, the suite has {len(request.session.items)}: measure and update"
