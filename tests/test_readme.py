import re
from pathlib import Path

import pytest

try:  # imported when the tests are collected: it sets PYGAME_HIDE_SUPPORT_PROMPT, which a test may not
    import gymnasium
except ImportError:
    gymnasium = None

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_tour_runs_learns_and_prints_what_the_readme_shows(capsys):
    text = README.read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    info = scope["info"]
    assert bool(info["solved"]) and float(info["mean_return"]) > -20.0
    printed = capsys.readouterr().out.splitlines()
    shown = [line.strip() for line in text.splitlines() if line.startswith("    iteration ")]
    assert shown[0] == printed[0].strip() and shown[1] == printed[1].strip()  # the seeded run's first lines
    last = float(shown[-1].split("| return ")[1].split()[0])
    assert shown[-1].split(" | ")[0] == printed[-1].split(" | ")[0]
    assert abs(float(printed[-1].split("| return ")[1].split()[0]) - last) < 1.0  # 100 updates on: float noise


def test_readme_gives_the_two_commands():
    text = README.read_text()
    assert "pip install torch==2.13.0 && pip install -e . && python trainers/more.py" in text
    assert 'pip install torch==2.13.0 && pip install -e ".[test]" && python -m pytest -q' in text


def test_readme_gymnasium_block_runs_and_prints_a_line_per_iteration(capsys):
    if gymnasium is None:
        pytest.skip("needs the gym extra")
    pytest.importorskip("mujoco")
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    code = next(block for block in blocks if "GymReplanningEnv" in block)
    exec(compile(code, "README.md", "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" | ")[0] for line in lines] == ["iteration 0", "iteration 1", "iteration 2"]
    assert all(" | kl " in line and "(bound 0.5)" in line for line in lines)
