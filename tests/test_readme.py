"""The README's promises that code can check: quick start, frame table, command list."""

import re
from pathlib import Path

from dbc.decode import frame_table
from hil.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_quick_start_is_two_commands_in_one_block():
    m = re.search(r"^## Quick start\n\n```sh\n(.*?)```", README, re.S | re.M)
    assert m, "README needs a 'Quick start' heading followed by one sh block"
    lines = [ln for ln in m.group(1).splitlines() if ln.strip()]
    assert len(lines) == 2
    assert "truck-hil demo" in lines[0] and "scripts/test.sh" in lines[1]
    for script in ("scripts/setup.sh", "scripts/test.sh"):
        assert (ROOT / script).exists()


def test_readme_frame_table_is_the_generated_one():
    table = frame_table().split("\n\n")[0].strip()
    assert table.startswith("| message |")
    assert table in README, "README frame table is stale: paste `truck-hil dbc table` (1st table)"


def test_every_subcommand_is_documented():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name in sub.choices:
        assert f"| `{name}` |" in README, f"README command table lacks {name!r}"
