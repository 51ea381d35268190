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
