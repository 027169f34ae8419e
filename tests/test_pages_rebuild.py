"""Every committed results page made from stored data (``results/``) is made again by the command
it quotes, byte for byte: no page holds a number its stored runs and its generator do not give."""

import shlex
from pathlib import Path

import pytest

from replan_torch.pages import report

try:  # imported when the tests are collected: it sets PYGAME_HIDE_SUPPORT_PROMPT, which a test may not
    import gymnasium  # noqa: F401
except ImportError:
    pass

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "results"


def rebuild_commands() -> list[tuple[str, str]]:
    """(page, command) for each committed page whose quoted report command reads ``results/``."""
    out = []
    for page in sorted(DOCS.glob("*.md")):
        for line in page.read_text().splitlines():
            command = line.strip()
            if line.startswith("    ") and command.startswith("python -m replan_torch.pages.report results/"):
                out.append((page.name, command))
    return out


def test_the_pages_made_from_stored_data():
    assert {"hole_reaching.md", "gymnasium.md"} <= {name for name, _ in rebuild_commands()}


@pytest.mark.parametrize("name, command", rebuild_commands(), ids=[n for n, _ in rebuild_commands()])
def test_a_page_is_made_again_from_its_stored_runs_byte_for_byte(name, command, tmp_path, monkeypatch, no_simulation):
    """... reading what its stored runs keep of its simulations, simulating nothing (``no_simulation``)."""
    argv = shlex.split(command)[3:]
    assert argv[-2:] == ["--out-dir", "docs/results"], command
    monkeypatch.chdir(ROOT)  # the stored runs are named relative to the checkout
    report.main([*argv[:-2], "--out-dir", str(tmp_path)])
    assert (tmp_path / name).read_text() == (DOCS / name).read_text()
    shown = report.shown_pictures((tmp_path / name).read_text())
    assert shown <= {p.name for p in tmp_path.glob("*.png")}


def test_a_page_computes_its_numbers_and_tests_from_the_trials(tmp_path, monkeypatch, no_simulation):
    """Change one trial's value in a copy of a stored run and the page made from it changes: its
    table's mean and the tests of the claims on it (the page reads the trials, not the stored means)."""
    import json
    import shutil

    run = tmp_path / "thesis2"
    shutil.copytree(ROOT / "results" / "hole_reaching" / "thesis2", run)
    report.main([str(run), "--out-dir", str(tmp_path / "before")])
    summary = json.loads((run / "summary.json").read_text())
    summary["configs"]["perturbed/nonstationary-r9"]["trials"]["final_return"][3] -= 1.0  # one trial of 160
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    report.main([str(run), "--out-dir", str(tmp_path / "after")])
    before, after = ((tmp_path / d / "hole_reaching.md").read_text().splitlines() for d in ("before", "after"))
    changed = [(b, a) for b, a in zip(before, after, strict=True) if a != b]
    assert any(a.startswith("| non-stationary |") for _, a in changed)  # the table's mean
    assert any("nonstationary-r4 - nonstationary-r9 = +" in a for _, a in changed)  # the claim's test
    # The unchanged copy makes the committed page (but for the report's command, which names the copy); the
    # changed one does not, so the rebuild test above fails on a changed trial.
    strip = lambda lines: [x for x in lines if not x.startswith("    python -m replan_torch.pages.report")]  # noqa: E731
    committed = strip((DOCS / "hole_reaching.md").read_text().splitlines())
    assert strip(before) == committed and strip(after) != committed


def test_the_bbob_page_is_made_again_from_its_stored_runs(tmp_path, monkeypatch):
    from benchmarks import bbob

    page = (DOCS / "bbob.md").read_text()
    command = next(line.strip() for line in page.splitlines() if line.startswith("    python -m benchmarks.bbob"))
    argv = shlex.split(command)[3:]
    assert argv[argv.index("--out") + 1] == "docs/results", command
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "bbob_runs.json").write_bytes((DOCS / "bbob_runs.json").read_bytes())
    monkeypatch.chdir(tmp_path)  # the page names its folder as the command did
    bbob.main([*argv, "--report-only"])
    assert (tmp_path / "docs" / "results" / "bbob.md").read_text() == page


def test_the_contextual_page_is_its_stored_runs_rendered():
    import json

    from benchmarks import contextual

    data = json.loads((DOCS / "contextual.json").read_text())
    assert contextual.render(data) == (DOCS / "contextual.md").read_text()
    assert "python -m benchmarks.contextual" in data["command"]


def test_the_speed_page_is_made_again_from_its_stored_measurements():
    import json

    from benchmarks import speed

    measured = json.loads((speed.STORE / "measured.json").read_text())
    assert speed.page(measured) == (DOCS / "speed.md").read_text()


def test_the_hole_reaching_options_page_is_its_stored_runs_rendered():
    import json

    from benchmarks import hole_reaching_options as options

    data = json.loads(options.DATA.read_text())
    assert options.render(data) == options.PAGE.read_text()
    assert data["command"].startswith("python -m benchmarks.hole_reaching_options")


def test_the_table_tennis_options_page_is_its_stored_runs_rendered():
    import json

    from benchmarks import table_tennis_options as options

    data = json.loads(options.DATA.read_text())
    assert options.render(data) == options.PAGE.read_text()
    assert data["command"].startswith("python -m benchmarks.table_tennis_options")
    # The target is the stored protocol run's converged return, as the table tennis page has it.
    assert data["target"] == options.reference(options.REFERENCE)["final_return"]["mean"]


def test_the_plan_time_page_is_its_stored_trials_rendered():
    import copy
    import json

    from benchmarks import table_tennis_plan_time as sweep

    data = json.loads(sweep.DATA.read_text())
    picture = sweep.PAGE.with_suffix(".png").name
    text = sweep.render(data, picture)
    assert text == sweep.PAGE.read_text()
    assert data["command"].startswith("python -m benchmarks.table_tennis_plan_time")
    # The page compares with the table tennis page's run, and computes its numbers from the trials.
    assert data["reference"]["run"] == "results/table_tennis/tt_measured"
    changed = copy.deepcopy(data)
    next(iter(changed["leads"].values()))["trials"][0]["final_return"] += 0.05
    assert sweep.render(changed, picture) != text


# The pages a generator of their own renders from stored data, each rebuilt by a test above or in
# its generator's test file (tests/test_cas_more_reference.py, tests/test_baselines.py).
RENDERED = {"bbob.md", "contextual.md", "speed.md", "hole_reaching_options.md", "table_tennis_options.md"}
RENDERED |= {"table_tennis_plan_time.md"}
RENDERED |= {"cas_more_reference.md", "baselines.md"} & {p.name for p in DOCS.glob("*.md")}


def test_every_results_page_is_rebuilt_by_a_test():
    pages = {p.name for p in DOCS.glob("*.md")} - {"index.md"}  # the site's index of the pages, not a page
    assert pages == RENDERED | {name for name, _ in rebuild_commands()}
