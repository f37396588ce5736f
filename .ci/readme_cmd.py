"""Print command line N (1 or 2) of the README's Quick start block, so CI runs exactly it."""

import pathlib
import re
import sys

text = pathlib.Path(__file__).resolve().parent.parent.joinpath("README.md").read_text()
section = text.split("## Quick start", 1)[1]
block = re.search(r"```[a-z]*\n(.*?)```", section, re.S)
assert block, "README has no fenced block under '## Quick start'"
lines = [ln for ln in block.group(1).splitlines() if ln.strip()]
assert len(lines) == 2, f"Quick start must hold exactly two command lines, found {len(lines)}"
print(lines[int(sys.argv[1]) - 1])
