"""The documents' examples run as printed: every ```python block of README.md and docs/*.md."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def python_blocks():
    for doc in DOCUMENTS:
        text = doc.read_text()
        for match in re.finditer(r"```python\n(.*?)```", text, re.S):
            line = text[:match.start()].count("\n") + 1
            yield pytest.param(match.group(1), id=f"{doc.relative_to(ROOT)}:{line}")


@pytest.mark.parametrize("code", list(python_blocks()))
def test_python_block_runs(code, monkeypatch):
    monkeypatch.chdir(ROOT)           # the examples name files from the project root
    exec(compile(code, "<document>", "exec"), {"__name__": "__doc_example__"})


def test_the_documents_have_examples():
    assert len(list(python_blocks())) >= 3
