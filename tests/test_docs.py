"""The documents say only what the repository holds: every repo path that README.md and docs/**/*.md
name exists, every relative link resolves, every Python block of the README runs as shown, and
docs/performance.md is what its generator makes from the committed benchmark files.

docs/notes/ is history, kept as written, and is not checked.
"""
from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import pytest

from egp_jax.training import checkpoint, runs, tensorboard
from experiments.bench import performance_doc

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
NOT_CHECKED = ("docs/notes/",)
# Run-time outputs and generated data: named in the docs, made by the commands, never committed
# (the run and data folders, and the entries of a run folder).
OUTPUT_ROOTS = ("runs", "data", checkpoint.LATEST_DIR, checkpoint.BEST_DIR, runs.RESTARTED_DIR, "eval",
                tensorboard.TENSORBOARD_DIR)
PATH_SUFFIXES = (".py", ".md", ".json", ".png", ".txt", ".cff")
SKIP_WALK = {".git", ".venv", "runs", "data", "__pycache__", ".pytest_cache", "cache"}
SNIPPET_TIMEOUT_S = 600  # generous: the planner example compiled in ~20 s (tests' XLA settings, loaded 2 cores)

FENCE = re.compile(r"^(```|~~~)")
CODE_SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
LINK = re.compile(r"\[[^\]\n]*\]\(([^)\s]+)\)")


def documents() -> list[pathlib.Path]:
    """README.md and every docs/**/*.md outside docs/notes/."""
    docs = sorted((REPO / "docs").rglob("*.md"))
    return [REPO / "README.md"] + [d for d in docs if not d.relative_to(REPO).as_posix().startswith(NOT_CHECKED)]


def prose(text: str) -> str:
    """`text` without its fenced code blocks (their lines are commands and layouts with placeholders)."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return "\n".join(out)


def python_blocks(text: str) -> list[str]:
    """The ```python blocks of a markdown text, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)


def _is_placeholder(part: str) -> bool:
    """`DIR`, `TABLE`, `seedS`, `<scan>`, `{a,b}`: a name the reader replaces."""
    return bool(re.search(r"[<>{}]", part) or re.fullmatch(r"[A-Z]+\d*", part) or re.fullmatch(r"[a-z_]+[A-Z]", part))


def path_candidate(word: str) -> str | None:
    """The repo path a word of a code span names, or None where it names none (not path-like, a URL,
    a placeholder, a run-time output, a home or absolute path)."""
    word = word.strip(",;:()[]\"'")
    if "=" in word:
        word = word.rsplit("=", 1)[1]
    if not word or "://" in word or word.startswith(("~", "/", "$", "-")):
        return None
    if "/" not in word and not word.endswith(PATH_SUFFIXES):
        return None
    if not re.fullmatch(r"[\w.\-/*]+", word):  # formulas like 1/sqrt(H), prose like x/y with spaces
        return None
    parts = [p for p in word.split("/") if p not in ("", ".", "..")]
    if any(_is_placeholder(p) for p in parts):
        return None
    if not parts or parts[0] in OUTPUT_ROOTS:
        return None
    if word.startswith("../") and not word.startswith("../shared/"):
        return None
    if word.startswith("../shared/") and not SHARED.is_dir():
        return None  # the real data sits beside the project on development machines only
    return word


def _basenames() -> set[str]:
    names = set()
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in SKIP_WALK]
        names.update(files)
        names.update(dirs)
    return names


def exists(word: str, basenames: set[str]) -> bool:
    """Whether the repo holds `word`: a path from the repository root (a glob: some match), or a bare
    file name found somewhere in the tree."""
    if "/" not in word:
        return word in basenames
    path = word.rstrip("/")
    if "*" in path:
        return any(REPO.glob(path))
    target = (REPO / path).resolve()
    return target.is_dir() if word.endswith("/") else target.exists()


def mentioned_paths(text: str) -> list[str]:
    """Every repo path named in the code spans of `text`'s prose."""
    found = []
    for span in CODE_SPAN.findall(prose(text)):
        for word in span.split():
            if (path := path_candidate(word)) is not None:
                found.append(path)
    return found


def broken_links(doc: pathlib.Path, text: str) -> list[str]:
    """Relative link targets of `doc` (images too) that do not exist beside it."""
    missing = []
    for target in LINK.findall(prose(text)):
        if "://" in target or target.startswith(("#", "mailto:")):
            continue
        path = target.split("#", 1)[0]
        if path and not (doc.parent / path).exists():
            missing.append(target)
    return missing


@pytest.mark.parametrize("doc", documents(), ids=lambda d: d.relative_to(REPO).as_posix())
def test_every_repo_path_a_document_names_exists(doc):
    basenames = _basenames()
    paths = mentioned_paths(doc.read_text())
    missing = sorted({p for p in paths if not exists(p, basenames)})
    assert not missing, f"{doc.relative_to(REPO)} names paths the repository does not hold: {missing}"


@pytest.mark.parametrize("doc", documents(), ids=lambda d: d.relative_to(REPO).as_posix())
def test_every_relative_link_resolves(doc):
    missing = broken_links(doc, doc.read_text())
    assert not missing, f"{doc.relative_to(REPO)} links to files that do not exist: {missing}"


def test_the_collector_finds_paths_and_leaves_placeholders_alone():
    text = ("See `egp_jax/agent/rollout.py`, `agent/rollout.py` and `docs/results/*/results.json`; run "
            "`make eval RUN=runs/synth`, `egp train --data DIR` with `--set data.features=DIR/x.tsv`; "
            "read `<scan>_connectivity.json`, `~/.cache/egp_jax/xla`, `https://arxiv.org/abs/2007.05655`, "
            "`1/sqrt(H)`, `runs/results/TABLE/ROW/seedS` and `conftest.py`.\n"
            "```\nDIR/connectivity/missing/file.json\n```\n")
    paths = mentioned_paths(text)
    assert paths == ["egp_jax/agent/rollout.py", "agent/rollout.py", "docs/results/*/results.json", "conftest.py"]
    basenames = _basenames()
    assert [exists(p, basenames) for p in paths] == [True, False, True, True]
    assert broken_links(REPO / "README.md", "[a](docs/design.md) [b](docs/nowhere.md) [c](https://x.org/y)") == \
        ["docs/nowhere.md"]


README_BLOCKS = python_blocks((REPO / "README.md").read_text())


def test_the_readme_has_python_blocks():
    assert README_BLOCKS, "README.md shows no ```python block (the planner example)"


@pytest.mark.parametrize("index", range(len(README_BLOCKS)))
def test_every_python_block_of_the_readme_runs_as_shown(index, tmp_path):
    script = tmp_path / f"readme_block_{index}.py"
    script.write_text(README_BLOCKS[index])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=SNIPPET_TIMEOUT_S)
    assert done.returncode == 0, f"README.md's python block {index} failed:\n{done.stderr[-4000:]}"


def test_the_performance_page_is_what_the_bench_files_give():
    assert performance_doc.main(["--check"]) == 0, \
        "docs/performance.md is stale: run `python -m experiments.bench.performance_doc`"


def test_the_performance_page_names_the_code_behind_its_file_and_skips_partial_runs(tmp_path):
    bench = REPO / "docs" / "bench"
    full = json.loads((bench / "results_2026-12-17T0343.json").read_text())
    full["provenance"] = {"commit": "0123456789abcdef", "dirty": True, "versions": {"jax": "0.10.2"}}
    (tmp_path / "results_2026-12-17T0343.json").write_text(json.dumps(full))
    partial = "r4r_presets_2026-12-17T2000.json"  # later, but the presets section only
    (tmp_path / partial).write_bytes((bench / partial).read_bytes())
    out = tmp_path / "performance.md"
    assert performance_doc.main(["--bench", str(tmp_path), "--out", str(out)]) == 0
    text = out.read_text()
    assert "from `" + str(tmp_path / "results_2026-12-17T0343.json") + "`" in text
    assert "commit `0123456789abcdef`, with uncommitted changes" in text
    assert partial in text and "commit unknown" in text  # listed, its code unknown
    assert performance_doc.main(["--bench", str(tmp_path), "--out", str(out), "--check"]) == 0
    out.write_text(text + "edited by hand\n")
    assert performance_doc.main(["--bench", str(tmp_path), "--out", str(out), "--check"]) == 1
