"""The README's Python example runs as written."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_api_example_runs(capsys):
    text = README.read_text()
    code = re.search(r"<!-- api-example -->\n```python\n(.*?)```", text, re.S).group(1)
    assert len(code.strip().splitlines()) <= 40
    exec(compile(code, "README.md", "exec"), {})
    assert "torch.Size([2, 10, 8])" in capsys.readouterr().out
