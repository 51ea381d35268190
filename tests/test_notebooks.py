"""The three notebooks execute top to bottom on tiny data (nbclient, the venv's python3 kernel)."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = ["01_quickstart", "02_evaluate", "03_ablations"]


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(
    name: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    trained_run: Path,
    tiny_overrides: tuple[str, ...],
) -> None:
    from nbclient import NotebookClient

    ckpt = trained_run / "checkpoints" / "last.ckpt"
    monkeypatch.setenv("VIMD_REPO", str(REPO))
    monkeypatch.setenv("VIMD_NB_OUT", str(tmp_path))
    monkeypatch.setenv("VIMD_NB_OVERRIDES", " ".join(tiny_overrides))
    monkeypatch.setenv("VIMD_NB_CKPT", str(ckpt))
    monkeypatch.setenv("VIMD_NB_ABLATIONS", "lowres_l1,full")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(REPO / "notebooks" / f"{name}.ipynb", as_version=4)
    client = NotebookClient(
        nb,
        timeout=600,
        kernel_name="python3",
        resources={"metadata": {"path": str(REPO / "notebooks")}},
    )
    client.execute()
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"
    ]
    assert not errors
    pictures = {
        "01_quickstart": ["01_quickstart.png"],
        "02_evaluate": ["02_error_maps.png", "02_sparsification.png", "eval/metrics.json"],
        "03_ablations": ["03_ablations.png", "report/table_ablation.md"],
    }[name]
    for p in pictures:
        assert (tmp_path / p).is_file(), p
    if name == "03_ablations":
        table = (tmp_path / "report" / "table_ablation.md").read_text()
        assert "| full |" in table and "| lowres_l1 |" in table
