import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_tour_runs_and_learns():
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    info = scope["info"]
    assert bool(info["solved"]) and float(info["mean_return"]) > -20.0


def test_readme_gives_the_two_commands():
    text = README.read_text()
    assert "pip install torch==2.13.0 && pip install -e . && python trainers/more.py" in text
    assert 'pip install torch==2.13.0 && pip install -e ".[test]" && python -m pytest -q' in text
