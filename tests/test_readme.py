"""The README's and docs' commands, examples and links stay true."""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PAGES = {p.relative_to(ROOT).as_posix(): p.read_text()
         for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]}
DOCS = ("concepts", "learner", "results", "reproducing", "certificate", "cluster", "decisions")


def _block(marker: str) -> str:
    match = re.search(rf"<!-- {marker} -->\s*```bash\n(.*?)```\s*<!-- /{marker} -->", README, re.S)
    assert match, f"README lacks the {marker} block"
    return match.group(1).strip()


def _code_blocks(lang: str) -> list[tuple[str, str]]:
    """``(page, code)`` of every fenced block of ``lang`` in the README and docs."""
    return [(name, m.group(1)) for name, text in PAGES.items()
            for m in re.finditer(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)]


def _commands(program: str) -> list[tuple[str, list[str]]]:
    """Every command line of a bash block that starts with ``program`` (continuations joined,
    comments dropped), split into arguments."""
    out = []
    for name, code in _code_blocks("bash"):
        for line in code.replace("\\\n", " ").splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words and words[0] == program:
                    out.append((name, words[1:]))
    return out


def test_readme_is_short_and_links_every_doc_page():
    assert len(README.splitlines()) <= 200
    for page in DOCS:
        assert f"(docs/{page}.md)" in README, page
        assert f"docs/{page}.md" in PAGES, page


def test_readme_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    main, test = _block("main-command"), _block("test-command")
    assert "pip install -e ." in main and "ni4c-bench" in main and "--quick" in main
    assert "--method ni4c,ppo,lqr" in main
    assert 'pip install -e ".[test]"' in test and test.endswith("pytest")
    ci = (ROOT / ".ci" / "run").read_text()
    assert "test-command" in ci
    extracted = subprocess.run(
        [
            "bash",
            "-c",
            "sed -n '/<!-- test-command -->/,/<!-- \\/test-command -->/p' README.md "
            "| grep -v -e '^<!--' -e '^```'",
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout.strip()
    assert extracted == test


def test_own_plant_example_runs_and_passes_check_env():
    code = re.search(r"### Your own plant.*?```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    env = namespace["env"]
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.unwrapped.system.name == "my-pendulum"
    np.testing.assert_allclose(env.unwrapped.f(np.zeros(2), np.zeros(1)), 0.0)
    assert env.render().ndim == 3


def test_python_example_fits_judges_saves_and_loads(tmp_path, monkeypatch, capsys):
    code = re.search(r"## In Python\n.*?```python\n(.*?)```", README, re.S).group(1)
    assert 'gym.make("NLinkPendulum-v0", n=2)' in code and "NI4C(env, seed=0)" in code
    assert "estimate_roa" in code and ".fit(" in code
    monkeypatch.chdir(tmp_path)  # it saves under runs/
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    res, agent, env = namespace["res"], namespace["agent"], namespace["env"]
    assert 0.0 <= res.fraction <= 1.0 and agent.samples_used > 0
    assert namespace["u"].shape == (1, 2)
    x = env.unwrapped.system.x_eq[None] + 0.05
    np.testing.assert_allclose(agent.policy(x), namespace["agent"].policy(x))
    assert (tmp_path / "runs" / "2link").is_dir()
    assert str(res.fraction) in capsys.readouterr().out


def test_docs_examples_compile_and_the_black_box_example_runs():
    blocks = _code_blocks("python")
    for name, code in blocks:
        compile(code, name, "exec")  # every snippet is valid Python
    runnable = [code for name, code in blocks
                if name == "docs/concepts.md" and "query_count" in code]
    assert runnable, "docs/concepts.md lacks its query-counting example"
    for code in runnable:
        exec(compile(code, "docs/concepts.md", "exec"), {})  # its asserts hold


def test_every_bench_command_in_the_docs_parses():
    from benchmarks.cli_args import parse_args

    commands = _commands("ni4c-bench")
    assert len(commands) >= 5
    for name, argv in commands:
        try:
            parse_args(argv)
        except SystemExit:  # a usage error
            pytest.fail(f"{name}: ni4c-bench {shlex.join(argv)}")


def test_every_train_command_in_the_docs_parses():
    from ni4c_learn.cli import _parser

    commands = _commands("ni4c-train")
    assert commands
    for name, argv in commands:
        try:
            _parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f"{name}: ni4c-train {shlex.join(argv)}")


def test_every_module_the_docs_run_exists():
    pattern = re.compile(r"python -m ([\w.]+)")
    modules = {(name, m) for name, text in PAGES.items() for m in pattern.findall(text)}
    assert any(m == "benchmarks.paper_report" for _, m in modules)
    missing = [(name, m) for name, m in sorted(modules) if importlib.util.find_spec(m) is None]
    assert not missing, missing


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


@pytest.mark.parametrize("page", sorted(PAGES))
def test_links_point_at_files_and_headings_that_exist(page):
    text = PAGES[page]
    base = (ROOT / page).parent
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        file = (base / path) if path else ROOT / page
        assert file.exists(), f"{page}: {target}"
        if anchor and file.suffix == ".md":
            slugs = {_slug(h) for h in re.findall(r"^#+ (.*)$", file.read_text(), re.M)}
            assert anchor in slugs, f"{page}: {target}"


def test_docs_describe_the_code_not_its_history():
    for page, text in PAGES.items():
        for word in ("session", "scratch", "/tmp/", "helper"):
            assert word not in text.lower(), f"{page} mentions {word!r}"
        if page != "docs/decisions.md":  # dates belong to the decisions log only
            assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text), page
