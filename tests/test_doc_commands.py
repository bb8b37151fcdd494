"""Every command the README, the docs and the model cards show a user still works as written.

A ``td3walker`` command parses with today's flags; a new training's preset, --config and --set
build a valid config; a shipped policy it names exists; a sweep file it names loads; a report
over the committed runs (``sweep report benchmarks/...``) runs; a repository file it names
exists. A ``python benchmarks/SCRIPT.py`` command names a script that exists and flags its
--help lists. A TOML block is a valid config file, or a valid sweep file. Training itself is
not run here: the examples that train are the Python ones (test_docs.py), cut short.

Upper-case words are placeholders (RUN_DIR, POLICY, FILE.toml); a bare ``td3walker COMMAND``
in prose names a command, and a synopsis's [optional parts] are left out. The lab notes (docs/notes/) are history, as dated, and not checked.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from td3walker import cli
from td3walker.config import TD3Config
from td3walker.errors import TD3WalkerError
from td3walker.sweep_file import parse_sweep
from td3walker.tune_file import parse_tune

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md",
         *sorted(p for p in (ROOT / "docs").rglob("*.md") if "notes" not in p.relative_to(ROOT / "docs").parts),
         *sorted((ROOT / "td3walker" / "policies").glob("*.md")),
         *sorted((ROOT / "benchmarks").rglob("README.md"))]
# a placeholder that stands where a flag wants a number or a known name
TYPED = {"N": "1000", "M": "2000", "S": "0", "X": "300", "NAME": "walker", "ID": "BipedalWalker-v3",
         "ENV_ID": "BipedalWalker-v3"}
ENV_ID = re.compile(r"[A-Z][A-Za-z0-9]*-v\d+")
PLACEHOLDER = re.compile(r"(?<![A-Za-z])[A-Z][A-Z0-9_]+(?![a-z])")  # RUN_DIR, runs/RUN, FILE.toml, HEAD_IP:6379
REPO_PATH = re.compile(r"(benchmarks|td3walker|docs|tests)/\S+")
SPAN = re.compile(r"`((?:td3walker|python3? benchmarks/[^`\s]+)(?: [^`]*)?)`")  # `td3walker ...`, not `td3walker/x.py`


def _commands(text: str) -> list[str]:
    """The shell commands of a page: each line of a ```bash block split at `&&`, and each inline
    code span that starts with `td3walker` or `python benchmarks/`, split at ', then' / '; then'."""
    found, block = [], None
    for line in text.splitlines():
        if line.strip().startswith("```"):
            block = line.strip()[3:] if block is None else None
            continue
        if block == "bash":
            found += [part.strip() for part in line.split("#")[0].split("&&")]
        elif block is None:
            for span in SPAN.findall(line):
                span = re.sub(r"\s*\([^)]*\)", "", span)  # a remark in brackets, as "(stopped by SIGTERM ...)"
                span = re.sub(r"\s*\[[^]]*\]", "", span)  # a synopsis's optional parts, as "[--out DIR]"
                found += re.split(r"[,;] then ", span)
    return [c for c in found if c.startswith(("td3walker", "python benchmarks/", "python3 benchmarks/"))]


def _toml_blocks(text: str) -> list[str]:
    return re.findall(r"^```toml\n(.*?)^```", text, flags=re.M | re.S)


def _params(extract) -> list:
    params = []
    for page in PAGES:
        for item in dict.fromkeys(extract(page.read_text())):  # each once per page
            params.append(pytest.param(item, id=f"{page.relative_to(ROOT)}: {item[:70]}"))
    return params


def _repo_paths(argv: list[str]) -> list[str]:
    """The arguments that name a file of this repository but that it does not have."""
    return [arg for arg in argv if REPO_PATH.fullmatch(arg) and not PLACEHOLDER.search(arg)
            and not list(ROOT.glob(arg))]


def _parse(argv: list[str]):
    """td3walker's own parsing of argv, or the usage error it would print."""
    if argv[:2] == ["sweep", "report"]:
        argv = ["sweep-report"] + argv[2:]
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        try:
            return cli.build_parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f"td3walker {' '.join(argv)}: {stderr.getvalue().strip().splitlines()[-1]}")


def _check_td3walker(argv: list[str]) -> None:
    if len(argv) == 1:  # a command named in prose: `td3walker sweep`
        assert argv[0] in {"COMMAND", *cli.COMMANDS} - {"sweep-report"}, f"no command '{argv[0]}'"
        return
    if argv[-1] == "--help":
        argv = argv[:-1] if argv[0] != "COMMAND" else ["presets"]
    argv = [TYPED.get(arg.rstrip("."), arg) for arg in argv]
    args = _parse(argv)
    if _repo_paths(argv):
        pytest.fail(f"td3walker {' '.join(argv)}: no such file in the repository: {', '.join(_repo_paths(argv))}")
    shipped = [arg for arg in argv[1:] if ENV_ID.fullmatch(arg)]
    for env_id in shipped:  # a policy named by its task (evaluate, compare, demo --env, export)
        if args.command in ("evaluate", "compare", "demo", "export"):
            import td3walker

            td3walker.load_policy(env_id)
    if args.command == "train" and not (args.resume or args.restart):
        try:
            cli.train_config(args)
        except TD3WalkerError as exc:
            pytest.fail(f"td3walker {' '.join(argv)}: {exc}")
    if args.command == "sweep" and (ROOT / args.file).is_file():
        parse_sweep((ROOT / args.file).read_text(), Path(args.file).stem, args.file)
    reads_only = args.command == "presets" or (args.command == "sweep-report" and not args.plot
                                               and not PLACEHOLDER.search(args.folder))
    if reads_only:  # quick, and writes nothing: run it
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            code = cli.main(argv)
        assert code == 0, out.getvalue()


def _check_script(argv: list[str]) -> None:
    script = ROOT / argv[1]
    assert script.is_file(), f"no script {argv[1]}"
    flags = [arg.split("=")[0] for arg in argv[2:] if arg.startswith("--")]
    if flags:
        usage = subprocess.run([sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True,
                               timeout=120)
        assert usage.returncode == 0, usage.stderr
        missing = [flag for flag in flags if not re.search(rf"{re.escape(flag)}\b", usage.stdout)]
        assert not missing, f"{argv[1]} has no {', '.join(missing)} (its --help: {usage.stdout})"


@pytest.mark.parametrize("command", _params(_commands))
def test_command_in_the_docs_works(command):
    argv = shlex.split(command)
    if argv[0] == "td3walker":
        _check_td3walker(argv[1:])
    else:
        _check_script(argv)


@pytest.mark.parametrize("block", _params(_toml_blocks))
def test_toml_block_is_a_valid_file(block):
    if "[search]" in block:
        parse_tune(block, "example", "the example tune file")
    elif "variants" in block:
        parse_sweep(block, "example", "the example sweep file")
    else:
        TD3Config.from_dict(__import__("tomllib").loads(block), base=TD3Config.preset("walker"),
                            source="the example config file")


def test_the_checks_catch_rot():
    """A flag that is gone, a --set key that does not exist and a file that is not shipped each fail."""
    for rotten in ("td3walker train --timesteps 1000", "td3walker train --set algorithm.lr=1e-3",
                   "td3walker evaluate benchmarks/average_report.py", "td3walker train --preset walker-turbo"):
        with pytest.raises(pytest.fail.Exception):
            _check_td3walker(shlex.split(rotten)[1:])
    with pytest.raises(AssertionError):
        _check_script(["python", "benchmarks/average_report.py"])
    assert _commands("a `td3walker train --seed 1, then td3walker report runs/r` (stopped)\n```bash\n"
                     "pip install -e . && td3walker demo   # watch\n```\n") == [
        "td3walker train --seed 1", "td3walker report runs/r", "td3walker demo"]
