"""Every Python block of README.md and docs/, and every script in examples/, runs as written,
on short scenes (`JAXNMPC_EXAMPLE_SECONDS`, the variable each of them reads)."""

import re
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SECONDS = "2"  # four samples: long enough for every line to run, short enough to compile alone
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def blocks():
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for i, code in enumerate(BLOCK.findall(page.read_text())):
            yield pytest.param(code, id=f"{page.relative_to(ROOT)}#{i}")


def test_the_readme_has_a_quickstart():
    assert len(BLOCK.findall((ROOT / "README.md").read_text())) >= 1


@pytest.mark.parametrize("code", list(blocks()))
def test_a_documented_block_runs(code, monkeypatch, tmp_path):
    monkeypatch.setenv("JAXNMPC_EXAMPLE_SECONDS", SECONDS)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "<documented block>", "exec"), {"__name__": "__main__"})


# the tuner's example is a whole-tool run (tests/test_tune.py and the shortest `jaxnmpc tune`
# test its pieces): under `-m slow` with the others of pyproject.toml
WHOLE_TOOL = {"tune_weights.py"}


@pytest.mark.parametrize("script", [
    pytest.param(p, id=p.name, marks=[pytest.mark.slow] if p.name in WHOLE_TOOL else [])
    for p in sorted((ROOT / "examples").glob("*.py"))])
def test_an_example_runs(script, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("JAXNMPC_EXAMPLE_SECONDS", SECONDS)
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(script), run_name="__main__")
    assert capsys.readouterr().out.strip()  # each reports what it found
