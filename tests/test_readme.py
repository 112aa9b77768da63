"""The README's example of defining a new hybrid system runs and solves its problem."""

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_new_system_snippet():
    text = README.read_text()
    block = re.search(r"<!-- readme-test -->\s*```python\n(.*?)```", text, re.S)
    assert block, "README lost its tested snippet"
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 25
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # the snippet asserts success itself
    result = namespace["result"]
    assert result.reached_goal and result.collision_free
