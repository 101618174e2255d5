"""The README cannot rot: its tables match the committed JSON, and every
```python block of README.md and docs/*.md runs as written."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# A block preceded by this comment builds C++ (export): run with `-m slow`.
SLOW_MARK = "<!-- readme-test: slow -->"
_BLOCK = re.compile(r"(?P<before>[^\n]*)\n```python\n(?P<code>.*?)\n```", re.S)
# A block followed by this text and a ```text block must print exactly that.
_PRINTED = re.compile(
    r"\s*On this repository's machine it printed:\n\n```text\n(.*?)\n```", re.S
)


def _blocks():
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in _BLOCK.finditer(text):
            line = text[: m.start("code")].count("\n") + 1
            slow = m.group("before").strip() == SLOW_MARK
            marks = [pytest.mark.slow] if slow else []
            printed = _PRINTED.match(text, m.end())
            out.append(
                pytest.param(
                    m.group("code"),
                    printed.group(1) if printed else None,
                    id=f"{path.relative_to(ROOT)}:{line}",
                    marks=marks,
                )
            )
    return out


BLOCKS = _blocks()


def test_every_doc_has_its_blocks_found():
    # the README has the quick start, the Panda, Arm7 and the export program
    readme = [p for p in BLOCKS if p.id.startswith("README.md:")]
    assert len(readme) >= 4


@pytest.mark.parametrize("code,expected", BLOCKS)
def test_python_block_runs_as_written(code, expected, tmp_path):
    # a fresh interpreter per block: each must be a complete program
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    if expected is not None:  # the output the document quotes
        assert result.stdout.strip() == expected.strip()


def test_readme_tables_match_committed_json():
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "readme_tables.py"), "--check"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]


def test_check_detects_a_stale_table(tmp_path):
    # --check must fail when a number in a generated table is changed
    sys.path.insert(0, str(ROOT / "scripts"))
    from readme_tables import SOURCES

    for rel in ("README.md", *SOURCES):
        dst = tmp_path / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes((ROOT / rel).read_bytes())
    readme = tmp_path / "README.md"
    text = readme.read_text()
    begin = text.index("<!-- begin: perf-gp -->")
    end = text.index("<!-- end: perf-gp -->")
    stale = text[begin:end].replace("| 1 |", "| 1 (stale) |", 1)
    assert stale != text[begin:end]
    readme.write_text(text[:begin] + stale + text[end:])
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "readme_tables.py"),
            "--check",
            "--root",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "-| 1 (stale) |" in result.stdout  # the diff names the stale line
