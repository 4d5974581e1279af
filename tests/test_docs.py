"""The README and the guides in docs/ do not go stale (issue 41 part 4):

* every relative link resolves, to a file and, with a ``#anchor``, to one of its headings;
* every code block is tagged ``python``, ``bash`` or ``text`` (nothing untagged hides a command);
* every command of a ``bash`` block passes its entry point's own checks: ``train.py``,
  ``python -m gnc_brax.compare|datasets|plot|inspection|mechanism_report|cross_task|offline_report``
  run their
  real ``main`` with what would train, collect, evaluate or read a run folder stubbed, and must return 0 (a renamed
  flag, a dropped choice or a value a check now refuses fails it); any other program must exist;
* (slow stage) every ``python`` block of docs/ runs as written, the blocks of one guide in order
  in one namespace, in an empty folder. The README's own block is run by
  ``tests/test_api.py::test_the_readmes_example_runs_as_written``.
"""
import importlib.util
import re
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tests.test_entry_points import stubbed  # noqa: E402,F401 (a fixture)

PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
FENCE = re.compile(r"^```(\S*)\n(.*?)^```", re.M | re.S)
OTHER_PROGRAMS = {"tensorboard", "nvidia-smi", "wandb"}


def blocks(page: Path, lang: str = None):
    found = [(m.group(1), m.group(2)) for m in FENCE.finditer(page.read_text())]
    return [body for tag, body in found if lang is None or tag == lang]


def commands(body: str):
    """The commands of a bash block: continuation lines joined, comments and blanks dropped,
    ``a && b`` split."""
    out = []
    for line in body.replace("\\\n", " ").split("\n"):
        words = shlex.split(line, comments=True)
        while words:
            cut = words.index("&&") if "&&" in words else len(words)
            if words[:cut]:
                out.append(words[:cut])
            words = words[cut + 1:]
    return out


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but - and _ dropped, spaces as -."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_front_page_is_a_front_page_and_every_guide_is_linked():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 220
    for guide in (ROOT / "docs").glob("*.md"):
        assert f"](docs/{guide.name}" in readme, guide.name


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    text = FENCE.sub("", page.read_text())
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue  # a URL
        path, _, fragment = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}: {target}"
        if fragment and dest.suffix == ".md":
            headings = [anchor(h) for h in re.findall(r"^#+ (.*)$", FENCE.sub("", dest.read_text()),
                                                      re.M)]
            assert fragment in headings, f"{page.name}: {target} (headings {headings})"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_code_block_says_what_it_is(page):
    tags = [m.group(1) for m in FENCE.finditer(page.read_text())]
    assert set(tags) <= {"python", "bash", "text"}, tags


@pytest.fixture
def no_run_folders(stubbed, monkeypatch, tmp_path):  # noqa: F811 (the fixture above)
    """Beyond ``stubbed``: no process group is joined, no dataset or run folder is read, no
    plot drawn and no comparison cell run."""
    from envs import get_spec
    from gnc_brax import compare, plot, distributed
    from gnc_brax.records import datasets
    from gnc_brax.offline import cli as offline_cli

    def dataset_for(path, env):
        spec = get_spec(env or "hopper")
        tiny = tmp_path / f"tiny-{spec.obs_size}-{spec.action_size}.hdf5"
        if not tiny.exists():
            import h5py
            rng = np.random.default_rng(0)
            with h5py.File(tiny, "w") as f:
                f["observations"] = rng.normal(size=(32, spec.obs_size)).astype(np.float32)
                f["actions"] = rng.uniform(-1, 1, (32, spec.action_size)).astype(np.float32)
                f["rewards"] = np.zeros(32, np.float32)
                f["next_observations"] = rng.normal(size=(32, spec.obs_size)).astype(np.float32)
                f["terminals"] = np.zeros(32, bool)
                f["timeouts"] = (np.arange(32) % 8) == 7
                f.attrs["env"] = env or "hopper"
        return real_load(tiny, env or "hopper")

    real_load = offline_cli.load_for_env
    monkeypatch.setattr(offline_cli, "load_for_env", dataset_for)
    monkeypatch.setattr(distributed, "initialize", lambda settings: None)
    real_read = datasets.load
    monkeypatch.setattr(datasets, "load", lambda path, *a, **k: real_read(path, *a, **k)
                        if Path(path).exists() else path)  # a documented name: not made here
    monkeypatch.setattr(datasets, "summary", lambda data: "")
    monkeypatch.setattr(compare, "run_cell", lambda *a, **k: None)
    monkeypatch.setattr(compare, "collect", lambda *a, **k: {})
    monkeypatch.setattr(compare, "write_tables", lambda out, cells: "")
    monkeypatch.setattr(plot, "run_folders", lambda path: [Path(path)])
    monkeypatch.setattr(plot, "read_curve", lambda run_dir, label: None)
    monkeypatch.setattr(plot, "plot", lambda *a, **k: None)
    from gnc_brax import cross_task, mechanism_report
    monkeypatch.setattr(mechanism_report, "run_folders", lambda path: [Path(path)])
    monkeypatch.setattr(mechanism_report, "report", lambda runs, out: "")
    monkeypatch.setattr(cross_task, "report", lambda folders, references, out, reps: "")
    from gnc_brax import offline_report
    monkeypatch.setattr(offline_report, "report", lambda cells, out, reps: "")


def entry_points():
    import train
    from gnc_brax import compare, cross_task, mechanism_report, offline_report, plot
    from gnc_brax.datasets.__main__ import main as datasets_main
    from gnc_brax.inspection import main as inspection_main
    return {"train.py": train.main, "gnc_brax.compare": compare.main, "gnc_brax.plot": plot.main,
            "gnc_brax.datasets": datasets_main, "gnc_brax.inspection": inspection_main,
            "gnc_brax.mechanism_report": mechanism_report.main,
            "gnc_brax.cross_task": cross_task.main, "gnc_brax.offline_report": offline_report.main}


DOCUMENTED = [(page.name, words) for page in PAGES for body in blocks(page, "bash")
              for words in commands(body)]


@pytest.mark.parametrize("page,words", DOCUMENTED,
                         ids=[f"{p}:{' '.join(w)[:60]}" for p, w in DOCUMENTED])
def test_every_documented_command_passes_its_entry_points_checks(no_run_folders, page, words,
                                                                 capsys):
    program, *argv = words
    if program in ("python", "python3") and argv[:1] == ["train.py"]:
        name, argv = "train.py", argv[1:]
    elif program in ("python", "python3") and argv[:1] == ["-m"]:
        name, argv = argv[1], argv[2:]
        if name in ("pytest", "venv"):
            return  # the README's set-up and test commands: .ci/run runs them as written
    elif program in (".", "pip"):
        ci = [w for body in [(ROOT / ".ci" / "run").read_text()] for w in commands(body)]
        assert any(words == line[i:i + len(words)] for line in ci for i in range(len(line))), \
            "the README's set-up is what CI installs"
        return
    elif program == "bash":
        assert (ROOT / argv[0]).is_file(), words
        return
    else:
        assert program in OTHER_PROGRAMS and (shutil.which(program) or importlib.util.find_spec(
            program.replace("-", "_"))), words
        return
    code = entry_points()[name](argv)
    assert code == 0, f"{page}: {' '.join(words)} -> {code}: {capsys.readouterr().err}"


GUIDE_BLOCKS = [(page, blocks(page, "python")) for page in PAGES[1:] if blocks(page, "python")]


@pytest.mark.slow
@pytest.mark.parametrize("page,code", GUIDE_BLOCKS, ids=[p.name for p, _ in GUIDE_BLOCKS])
def test_every_python_block_of_the_guides_runs(page, code, tmp_path, monkeypatch):
    missing = [m for body in code for m in re.findall(r"^import (\w+)", body, re.M)
               if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"{page.name} needs {', '.join(missing)} (an extra not installed)")
    monkeypatch.chdir(tmp_path)
    scope = {"__name__": page.stem}
    for i, body in enumerate(code):
        exec(compile(body, f"{page.name} (block {i + 1})", "exec"), scope)
