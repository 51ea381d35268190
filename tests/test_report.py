"""vimd-report on hand-written sweep dirs laid out as Hydra multiruns write them."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import pytest
import yaml

from vimd.workflow.report import find_runs, main, write_report

ABLATIONS = {
    # name: (full_res, gru, uncertainty, loss)
    "lowres_l1": (False, False, False, "l1"),
    "no_gru": (True, False, False, "l1"),
    "full": (True, True, True, "laplace"),
}


def _metrics(base: float) -> dict[str, float]:
    return {
        "mae": base,
        "rmse": 2 * base,
        "absrel": base / 1000,
        "imae": base / 2,
        "irmse": base,
        "iabsrel": base / 2000,
        "n_images": 16,
    }


def _write_run(
    root: Path, name: str, metrics: dict, overrides: list[str], cfg: dict, choices: dict
) -> Path:
    run = root / name
    (run / ".hydra").mkdir(parents=True)
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    (run / ".hydra" / "hydra.yaml").write_text(
        yaml.safe_dump({"hydra": {"runtime": {"choices": choices}}})
    )
    return run


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    root = tmp_path / "multirun"
    job = 0
    for i, (abl, (fr, gru, unc, loss)) in enumerate(ABLATIONS.items()):
        for seed in (1, 2):
            # model error 100 - 10 i, +-1 between seeds; GA always 200.
            val = 100.0 - 10 * i + (1.0 if seed == 2 else -1.0)
            _write_run(
                root,
                f"{job}_ablation={abl},seed={seed}",
                {
                    "units": {"mae": "mm", "rmse": "mm", "imae": "1/km", "irmse": "1/km"},
                    "ga": {"0": _metrics(200.0)},
                    "scaffold": {"0": _metrics(150.0)},
                    "vimd": {"0": _metrics(val)},
                },
                [f"ablation={abl}", f"seed={seed}"],
                {
                    "seed": seed,
                    # the keys conf/ablation/*.yaml set
                    "model": {
                        "iterations": 3 if gru else 0,
                        "uncertainty": unc,
                        "loss": {"kind": loss, "supervision": "full" if fr else "low"},
                    },
                },
                {"ablation": abl, "model": "vimd"},
            )
            job += 1
    # A reduction sweep of SML (Tab. II needs GA, SML and Ours per reduction level).
    _write_run(
        root,
        f"{job}_model=sml",
        {
            "ga": {r: _metrics(200.0 + r_i) for r_i, r in enumerate(["0", "10", "50"])},
            "sml": {r: _metrics(120.0 + 10 * r_i) for r_i, r in enumerate(["0", "10", "50"])},
        },
        ["model=sml"],
        {"seed": 42},
        {"ablation": "full", "model": "sml"},
    )
    # Clutter that must be ignored: wandb files, a run still running (no metrics.json).
    (root / "wandb").mkdir()
    (root / "wandb" / "metrics.json").write_text("not json")
    (root / "99_running" / ".hydra").mkdir(parents=True)
    return root


def test_find_runs_reads_overrides_and_choices(sweep: Path, tmp_path: Path) -> None:
    runs = find_runs(sweep)
    assert len(runs) == 7
    hidden = tmp_path / ".hidden_parent"
    sweep.rename(hidden)  # a sweep below a dot-folder is still found
    assert len(find_runs(hidden)) == 7
    hidden.rename(sweep)
    assert sorted({r.ablation for r in runs}) == ["full", "lowres_l1", "no_gru"]
    assert {r.seed for r in runs if r.ablation == "no_gru"} == {"1", "2"}


def test_ablation_and_reduction_tables(sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    written = write_report(sweep, out)
    md = written["ablation_md"].read_text()
    rows = {
        tuple(c.strip() for c in line.split("|")[1:3]): line
        for line in md.splitlines()
        if line.startswith("| ")
    }
    # full: mean of 79 and 81 = 80 MAE, RMSE 160, std of (158, 162) = 2.83; every switch on.
    full = [c.strip() for c in rows[("full", "Ours")].split("|")[1:-1]]
    assert full[:5] == ["full", "Ours", "laplace", "160.00 ± 2.83", "80.00 ± 1.41"]
    assert full[-4:] == ["✓", "✓", "✓", "2"]
    lowres = [c.strip() for c in rows[("lowres_l1", "Ours")].split("|")[1:-1]]
    assert lowres[3] == "200.00 ± 2.83" and lowres[-4:] == ["✗", "✗", "✗", "2"]
    assert [c.strip() for c in rows[("no_gru", "Ours")].split("|")[1:-1]][-4:] == [
        "✓",
        "✗",
        "✗",
        "2",
    ]
    # The SML run is a model run too, but without an ablation choice of its own it keeps the
    # recorded default ("full") and its own method row.
    assert ("full", "SML") in rows
    # GA and scaffold side by side (one row each, pooled over the runs: GA 200 in all seven,
    # scaffold 150 in the six vimd runs), and every model row's change against both.
    header = [c.strip() for c in md.splitlines()[2].split("|")[1:-1]]
    ga = dict(zip(header, [c.strip() for c in rows[("–", "GA")].split("|")[1:-1]], strict=True))
    sc = dict(
        zip(header, [c.strip() for c in rows[("–", "scaffold")].split("|")[1:-1]], strict=True)
    )
    assert ga["MAE"] == "200.00" and sc["MAE"] == "150.00" and ga["Runs"] == "7"
    full_d = dict(zip(header, full, strict=True))
    assert full_d["MAE vs GA"] == "-60.0 %" and full_d["MAE vs scaffold"] == "-46.7 %"

    with written["reduction_csv"].open() as f:
        table = list(csv.DictReader(f))
    by_red = {r["Reduction %"]: r for r in table}
    assert list(by_red) == ["0", "10", "50"]
    # GA at 0 %: six runs at 200 and the SML run's 200 -> 200; RMSE doubles MAE.
    assert float(by_red["0"]["RMSE GA"]) == pytest.approx(400.0)
    assert float(by_red["10"]["MAE SML"]) == pytest.approx(130.0)
    # One labelled column per ablation (mean over its two seeds), not one "Ours" pooling the
    # three ablations (the pooled 90 was the issue).
    assert "MAE Ours" not in by_red["0"]
    for abl, mae in (("lowres_l1", 100.0), ("no_gru", 90.0), ("full", 80.0)):
        assert float(by_red["0"][f"MAE Ours ({abl})"]) == pytest.approx(mae)
        assert by_red["10"][f"MAE Ours ({abl})"] == "–"  # no vimd run at 10 %
    assert float(by_red["0"]["MAE scaffold"]) == pytest.approx(150.0)
    assert by_red["0"]["MAE Ours (full) vs GA"] == "-60.0 %"
    assert by_red["0"]["MAE Ours (full) vs scaffold"] == "-46.7 %"
    assert by_red["0"]["MAE SML vs GA"] == "-40.0 %"
    # The best method of a row is bold in Markdown (Ours (full) at 0 %: 80 < ... < GA 200).
    red_md = written["reduction_md"].read_text()
    assert "**80.00**" in red_md and "**130.00**" in red_md

    for key in ("ablation_png", "reduction_png"):
        img = cv2.imread(str(written[key]))
        assert img is not None and img.shape[0] > 100
    with written["runs_csv"].open() as f:
        assert len(list(csv.reader(f))) == 1 + 6 * 3 + 3 * 2


def test_cli_prints_tables_and_rejects_bad_input(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(sweep), "--out", str(tmp_path / "r"), "--table", "ablation"]) == 0
    out = capsys.readouterr().out
    assert "Ablations" in out and "Sparse point reduction" not in out
    assert (tmp_path / "r" / "table_ablation.csv").is_file()

    assert main([str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err

    bad = tmp_path / "bad" / "0_run"
    bad.mkdir(parents=True)
    (bad / "metrics.json").write_text(json.dumps({"vimd": {"0": {"mae": 1.0}}}))
    assert main([str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "metrics.json" in err and "lacks metrics" in err

    assert main([str(tmp_path / "r")]) == 2  # a dir without any run
    assert "no metrics.json" in capsys.readouterr().err


def test_custom_switch_paths(sweep: Path, tmp_path: Path) -> None:
    written = write_report(
        sweep,
        tmp_path / "r2",
        tables=("ablation",),
        switches={"Warp": ("model.iterations",), "Missing": ("no.such.key",)},
    )
    header = written["ablation_md"].read_text().splitlines()[2]
    assert "Warp" in header and "Missing" in header
    full_row = next(
        line
        for line in written["ablation_md"].read_text().splitlines()
        if "| full | Ours |" in line
    )
    assert full_row.rstrip().endswith("| ✓ | ? | 2 |")


def test_bar_charts_never_mix_units(sweep: Path, tmp_path: Path) -> None:
    """The ablation chart had mm (MAE/RMSE) and 1/km (iMAE/iRMSE) on one axis."""
    from vimd.workflow.report.charts import series_name, split_by_unit

    series = {series_name(k): [1.0] for k in ("rmse", "mae", "irmse", "imae")}
    panels = split_by_unit(series)
    assert panels == {
        "mm": {"RMSE [mm]": [1.0], "MAE [mm]": [1.0]},
        "1/km": {"iRMSE [1/km]": [1.0], "iMAE [1/km]": [1.0]},
    }
    written = write_report(sweep, tmp_path / "r3", tables=("ablation",))
    img = cv2.imread(str(written["ablation_png"]))
    # Two panels side by side: wider than tall by far.
    assert img is not None and img.shape[1] > 2 * img.shape[0]
