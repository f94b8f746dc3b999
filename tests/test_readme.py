"""The README's commands and its bring-your-own-plant example stay true."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
from gymnasium.utils.env_checker import check_env

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _block(marker: str) -> str:
    match = re.search(rf"<!-- {marker} -->\s*```bash\n(.*?)```\s*<!-- /{marker} -->", README, re.S)
    assert match, f"README lacks the {marker} block"
    return match.group(1).strip()


def test_readme_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    main, test = _block("main-command"), _block("test-command")
    assert "pip install -e ." in main and "ni4c-bench" in main and "--quick" in main
    assert 'pip install -e ".[test]"' in test and test.endswith("pytest")
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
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
        cwd=Path(__file__).resolve().parents[1],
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
