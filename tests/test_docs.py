"""The documentation: the site builds with no warning and its links resolve, the config reference
lists every key, and every Python example in the README and docs/ runs as pasted.

An example that is not meant to run here (a long training) has ``<!-- no-test -->`` on the line
before its fence; ``<!-- test-setup: COMMAND -->`` there runs COMMAND first in the example's folder.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import re
import shlex
import subprocess
import sys
import urllib.parse
from pathlib import Path

import pytest

from td3walker.config import DESCRIPTIONS, TD3Config

from test_tables import load_tables  # benchmarks/tables.py, which writes docs/config.md's reference

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
EXAMPLE_TIMEOUT = 300  # seconds; a guard against a hung example, far above what one takes
COMMENT = re.compile(r"<!--\s*(no-test|test-setup:\s*(?P<setup>.*?))\s*-->")


def python_examples() -> list:
    """A pytest param per ```python block: (page, line, code, setup commands), skipped if no-test."""
    params = []
    for page in PAGES:
        lines = page.read_text().splitlines()
        for i, line in enumerate(lines):
            if line.strip() != "```python":
                continue
            end = next(j for j in range(i + 1, len(lines)) if lines[j].strip() == "```")
            notes, j = [], i - 1
            while j >= 0 and COMMENT.fullmatch(lines[j].strip()):  # the comments right before the fence
                notes.append(COMMENT.fullmatch(lines[j].strip()))
                j -= 1
            setup = [m["setup"] for m in notes if m["setup"]]
            name = f"{page.relative_to(ROOT)}:{i + 1}"
            marks = [pytest.mark.skip(reason="marked no-test")] if any(m[1] == "no-test" for m in notes) else []
            params.append(pytest.param(name, "\n".join(lines[i + 1:end]) + "\n", setup, id=name, marks=marks))
    return params


def config_keys() -> list[str]:
    config = TD3Config()
    return [f"{section.name}.{key.name}" for section in dataclasses.fields(config)
            for key in dataclasses.fields(getattr(config, section.name))]


def test_config_reference_lists_every_key_with_its_description():
    reference = load_tables().config_reference()
    rows = {line.split("|")[1].strip(" `"): line for line in reference.splitlines() if line.startswith("| `")}
    for key in config_keys():
        assert key in rows, f"{key} missing from the config reference"
        assert DESCRIPTIONS[key] in rows[key].replace("\\|", "|")


def test_every_function_the_api_page_documents_is_exported_by_the_package():
    import td3walker

    documented = re.findall(r"^::: td3walker\.api\.(\w+)$", (ROOT / "docs" / "api.md").read_text(), re.M)
    assert documented and set(documented) <= set(td3walker.__all__), set(documented) - set(td3walker.__all__)
    assert all(getattr(td3walker, name) is getattr(importlib.import_module("td3walker.api"), name) for name in documented)


def broken_links(site: Path) -> list[str]:
    """Every relative href or src of the built pages that names a missing file or anchor."""
    pages = {p.resolve(): p.read_text() for p in site.rglob("*.html")}
    ids = {path: set(re.findall(r'id="([^"]+)"', text)) for path, text in pages.items()}
    broken = []
    for path, text in pages.items():
        if path.name == "404.html":  # written with links from the site's root, for a web server
            continue
        for link in re.findall(r'(?:href|src)="([^"]+)"', text):
            if re.match(r"^[a-z][a-z0-9+.-]*:|^//", link):
                continue
            file, _, anchor = urllib.parse.unquote(link).partition("#")
            target = (path.parent / file).resolve() if file else path
            if not target.exists() or (anchor and target.suffix == ".html" and anchor not in ids.get(target, ())):
                broken.append(f"{path.relative_to(site.resolve())}: {link}")
    return broken


@pytest.mark.slow
def test_site_builds_strict_with_working_links(tmp_path):
    pytest.importorskip("mkdocs")
    site = tmp_path / "site"
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")  # Material's notice about MkDocs 2, not about this site
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=EXAMPLE_TIMEOUT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "WARNING" not in proc.stderr, proc.stderr
    assert broken_links(site) == []
    reference = (site / "config.html").read_text()
    assert all(key in reference for key in config_keys())


@pytest.mark.slow
@pytest.mark.parametrize("name, code, setup", python_examples())
def test_python_example_runs(name, code, setup, tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg", PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    for command in setup:
        done = subprocess.run(shlex.split(command), cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=EXAMPLE_TIMEOUT)
        assert done.returncode == 0, f"{name}: setup `{command}` failed:\n{done.stdout}{done.stderr}"
    script = tmp_path / "example.py"
    script.write_text(code)
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=EXAMPLE_TIMEOUT)
    assert done.returncode == 0, f"{name} failed:\n{done.stdout}{done.stderr}"
