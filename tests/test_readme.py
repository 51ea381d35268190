"""The README says what the code does: set-up, pointers, the config table, the Python API's
printout. (Its commands are exercised as written in test_cli_workflow.py, test_export.py and
test_docker.py.)"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import yaml

from vimd.workflow.inference import PredictedFrame

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def test_makefile_pointer_to_install_resolves() -> None:
    makefile = (REPO / "Makefile").read_text()
    (section,) = re.findall(r'see README, "(\w+)"', makefile)
    assert f"\n## {section}\n" in README
    pins = re.search(r"TORCH_PINS \?= (.+)", makefile).group(1).strip()
    assert f"pip install {pins}" in README


def test_readme_says_how_to_use_the_venv_and_why_it_is_large() -> None:
    assert "source .venv/bin/activate" in README and ".venv/bin/python train.py" in README
    assert "Why `.venv` is about 6.5 GB" in README and "CUDA" in README


def test_every_notebook_is_mentioned() -> None:
    for nb in sorted((REPO / "notebooks").glob("*.ipynb")):
        assert nb.name in README, nb.name


def test_config_table_describes_trainer_default() -> None:
    row = next(line for line in README.splitlines() if line.startswith("| `trainer` |"))
    assert "short CPU run" not in row.split("`cpu`")[0]
    default = yaml.safe_load((REPO / "conf" / "trainer" / "default.yaml").read_text())
    assert default["max_epochs"] == 25 and "25 epochs" in row


def test_print_frames_shows_what_the_readme_says() -> None:
    comment = README.split("print(frames[0])", 1)[1].split("```", 1)[0]
    listed = re.findall(r"\b([a-z_]+)\b", comment.split("PredictedFrame(", 1)[1])
    fields = [f.name for f in dataclasses.fields(PredictedFrame)]
    assert listed == fields
    text = str(PredictedFrame("f", Path("d.png"), Path("d.npy"), None, None, "seq", "0001"))
    assert all(f"{name}=" in text for name in fields)


def test_readme_multirun_command_is_the_tested_one() -> None:
    assert "python train.py -m ablation=full,no_gru" in README
    assert "python train.py ckpt_path=last hydra.run.dir=logs/train/runs/<run>" in README


def test_pyproject_reads_without_setuptools_warnings() -> None:
    """`pip install -e .` printed setuptools' `project.license` deprecation three times."""
    import warnings

    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dist = apply_configuration(Distribution(), REPO / "pyproject.toml")
    assert dist.metadata.license_expression == "MIT"
    # The old `license = { text = "MIT" }` gave "`project.license` as a TOML table is deprecated".
    assert not [str(w.message) for w in caught], [str(w.message)[:100] for w in caught]


def test_readme_is_a_user_guide_that_points_to_the_results_page() -> None:
    """At most 300 lines, no dated measurements or machine loads (figures live in
    docs/results.md, which the benchmarks write), and the make targets it names exist."""
    assert len(README.splitlines()) <= 300
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", README), "a dated reference"
    assert "load average" not in README and "docs/results.md" in README
    phony = re.search(r"^\.PHONY: (.+)$", (REPO / "Makefile").read_text(), re.M).group(1).split()
    named = set(re.findall(r"`make ([a-z-]+)", README)) | set(
        re.findall(r"^make (\w+)", README, re.M)
    )
    assert named and named <= set(phony), named - set(phony)


def test_commands_the_workflow_tests_run_are_written_in_the_readme() -> None:
    """test_cli_workflow.py, test_export.py and test_train.py run these README lines as a user
    types them; a README edit that changes one must change the test too."""
    for command in (
        "python train.py -m ablation=full,no_gru",
        "python train.py -m ablation='glob(*)'",
        "python train.py ckpt_path=last hydra.run.dir=logs/train/runs/<run>",
        "python eval.py ckpt_path=<no_gru run>",
        "vimd-export --checkpoint <run>/checkpoints/last.ckpt --out refiner.onnx --iters 3 "
        "--height 240 --width 320",
    ):
        assert command in README, command


def test_markdown_links_of_the_readme_and_docs_resolve() -> None:
    """Every relative link of README.md and docs/**/*.md names a file or folder that exists
    (the dated reports moved to docs/notes/)."""
    pages = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            if not (page.parent / target).exists():
                broken.append(f"{page.relative_to(REPO)}: {target}")
    assert not broken, broken


def test_architecture_has_a_line_per_module() -> None:
    """docs/architecture.md's tree names every module of src/vimd (the `__init__.py` files by
    one line) and no module that is gone, as `- `vimd/<path>.py` — role` lines."""
    text = (REPO / "docs" / "architecture.md").read_text()
    listed = set(re.findall(r"^- `(vimd/[\w/]+\.py)` — \S", text, re.M))
    src = REPO / "src"
    modules = {
        p.relative_to(src).as_posix()
        for p in src.rglob("*.py")
        if p.name != "__init__.py" or p.parent == src / "vimd"
    }
    assert modules - listed == set(), "modules without a line in docs/architecture.md"
    assert listed - modules == set(), "lines of docs/architecture.md naming no module"
