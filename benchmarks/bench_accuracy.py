"""Accuracy benchmark: does VIMD beat GA, GA x scaffold and SML on worlds it never trained on?

Runs the user's own commands, nothing else:

1. ``python train.py experiment=synthetic_benchmark`` (VIMD) and the same with ``model=sml``,
   each in ``<out>/runs/<model>`` and capped at ``--budget-min`` minutes of training
   (``trainer.max_time``; the recipe itself stops at ``trainer.max_steps=1300``). The trainings
   run one after the other with all cores (``--train-jobs 1``): a VIMD step took 1.87 s with
   two threads against 2.4-3.2 s on one thread beside a second training (2026-12-22 machine),
   so 1,300 steps fit the 45 minutes one at a time (~41 min of steps) but not two at once.
   ``--skip-train`` reuses the run directories.
2. ``python eval.py ckpt_path=<run>/checkpoints/last.ckpt data=<world>
   eval.reduction=[0,50,80]`` (VIMD also with ``eval.iters=[0,K]``) and ``python eval.py
   model=ga|scaffold data=<world> ...`` (the scaffold also with the knot outlier test VIMD's
   aligner uses, ``scaffold_robust``) on every world: the held-out sequences of the training
   generator (``synthetic_large``, in distribution) and worlds made with generator settings
   training never used (``synthetic_ood_prior``: a prior-error family and amplitude outside the
   training ranges; ``synthetic_ood_noise``: 8 % outliers, density 500, other scenes/FOV).
3. Prints the six metrics of every method with its iMAE ratios to GA, scaffold and SML, checks
   the targets, and writes ``report.md``, ``report.csv`` and ``report.png`` (iMAE bars) to
   ``<out>``.

    .venv/bin/python benchmarks/bench_accuracy.py --out logs/bench_accuracy --budget-min 45

A run of the shipped recipe (no ``--train-arg``, the default models and iterations) also
writes the accuracy section of ``docs/results.md`` (:mod:`results_page`), stamped with the
commit, date and machine it was measured on (saved as ``<out>/stamp.json``);
``--write-results <out>`` writes that section again from an earlier run's ``report.csv``,
``report.md`` and ``stamp.json`` without running anything.

Targets (issue "Make the method work"; printed as PASS/MISS, never asserted): on every
out-of-distribution world VIMD iMAE <= 0.75x GA, <= 0.92x SML and <= 0.85x the better of GA
and scaffold, VIMD with K iterations <= 0.97x with 0, never worse than GA on any metric; on the
in-distribution split <= 0.6x GA. Ratios are judged at 0 % point reduction.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import results_page

REPO = Path(__file__).resolve().parents[1]
METRICS = ("mae", "rmse", "absrel", "imae", "irmse", "iabsrel")
IN_DISTRIBUTION = "synthetic_large"
OUT_OF_DISTRIBUTION = ("synthetic_ood_prior", "synthetic_ood_noise")
REDUCTIONS = (0, 50, 80)
# Reference-pose perturbation of the sensitivity pass (m, deg): about half the 0.10 m keyframe
# baseline, so a model that uses its poses must get clearly worse with them.
POSE_NOISE = (0.05, 1.0)
# --reuse-evals: keep the metrics.json of evaluations that already finished (set by main).
REUSE_EVALS = False


def run(cmd: list[str], log: Path, threads: int | None = None) -> float:
    """Run ``cmd`` in the repository, output to ``log``; seconds taken (raises on failure)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if threads is not None:
        env |= {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    t0 = time.time()
    with log.open("w") as fh:
        proc = subprocess.run(
            cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT, check=False, env=env
        )
    if proc.returncode != 0:
        tail = log.read_text().splitlines()[-30:]
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n" + "\n".join(tail))
    return time.time() - t0


def train(
    model: str, out: Path, budget_min: float, extra: list[str], threads: int | None
) -> tuple[Path, float]:
    run_dir = out / "runs" / model
    minutes = int(budget_min)
    # VIMD is the experiment's own model (model=vimd); any other is named.
    cmd = [sys.executable, "train.py", "experiment=synthetic_benchmark"]
    cmd += [] if model == "vimd" else [f"model={model}"]
    cmd += [f"hydra.run.dir={run_dir}", "logger=csv", f"trainer.max_time=00:00:{minutes:02d}:00"]
    seconds = run(cmd + extra, out / "logs" / f"train_{model}.log", threads)
    return run_dir, seconds


# The baselines evaluated without a checkpoint: name -> eval.py model overrides.
BASELINES = {
    "ga": ["model=ga"],
    "scaffold": ["model=scaffold"],
    "scaffold_robust": ["model=scaffold", "model.aligner.outlier_threshold=0.25"],
}


def evaluate(
    out: Path,
    world: str,
    name: str,
    model_args: list[str],
    iters: int | None,
    threads: int | None,
    pose_noise: bool = False,
) -> dict[str, dict]:
    """``metrics.json`` of one ``eval.py`` run: ``{method: {reduction: {metric: value}}}``.

    ``pose_noise``: the sensitivity pass instead (``iters`` iterations, 0 % reduction, the
    references' poses perturbed by :data:`POSE_NOISE`)."""
    eval_dir = out / "eval" / f"{name}_{world}"
    if REUSE_EVALS and (eval_dir / "metrics.json").is_file():
        return json.loads((eval_dir / "metrics.json").read_text())
    cmd = [sys.executable, "eval.py", f"data={world}", f"hydra.run.dir={eval_dir}", *model_args]
    if pose_noise:
        cmd += ["eval.reduction=[0]", f"eval.pose_noise=[[{POSE_NOISE[0]},{POSE_NOISE[1]}]]"]
        cmd += [f"eval.iters=[{iters}]", "eval.uncertainty=false"]
    else:
        cmd += [f"eval.reduction=[{','.join(map(str, REDUCTIONS))}]"]
    if iters and not pose_noise:
        cmd += [f"eval.iters=[0,{iters}]"]
    run(cmd, out / "logs" / f"eval_{name}_{world}.log", threads)
    return json.loads((eval_dir / "metrics.json").read_text())


def collect(out: Path, runs: dict[str, Path], iters: int, jobs: int) -> list[dict]:
    """One row per (world, reduction, method); ``jobs`` evaluations run at once."""
    threads = 1 if jobs > 1 else None
    worlds = (IN_DISTRIBUTION, *OUT_OF_DISTRIBUTION)
    tasks: dict[tuple[str, str], tuple[list[str], int | None]] = {}
    for world in worlds:
        for name, args in BASELINES.items():
            tasks[(world, name)] = (args, None)
        for model, ckpt in runs.items():
            tasks[(world, model)] = ([f"ckpt_path={ckpt}"], iters if model == "vimd" else None)
            if model == "vimd":
                tasks[(world, "vimd_pose_noise")] = ([f"ckpt_path={ckpt}"], iters)
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {
            key: pool.submit(
                evaluate, out, key[0], key[1], args, it, threads, key[1] == "vimd_pose_noise"
            )
            for key, (args, it) in tasks.items()
        }
        done = {key: f.result() for key, f in futures.items()}
    rows: list[dict] = []
    for world in worlds:
        results: dict[str, dict] = {}
        for name in BASELINES:
            results[name] = done[(world, name)]["scaffold" if "scaffold" in name else name]
        if "sml" in runs:
            results["sml"] = done[(world, "sml")]["sml"]
        if "vimd" in runs:
            res = done[(world, "vimd")]
            results["vimd[0 it]"] = res["vimd[iters=0]"]
            results[f"vimd[{iters} it]"] = res[f"vimd[iters={iters}]"]
            noisy = done[(world, "vimd_pose_noise")]
            t, r = POSE_NOISE
            results[f"vimd[{iters} it, poses +{t:g}m/{r:g}deg]"] = noisy[
                f"vimd[iters={iters},pose_noise={t:g}m/{r:g}deg]"
            ]
        for red in REDUCTIONS:
            key = str(red)
            base = {m: results[m][key]["imae"] for m in results if key in results[m]}
            best = min(base["ga"], base["scaffold"], base["scaffold_robust"])
            for method, per_red in results.items():
                if key not in per_red:  # the pose-noise pass runs at 0 % only
                    continue
                m = per_red[key]
                row = {"world": world, "reduction": red, "method": method}
                row |= {k: m[k] for k in METRICS}
                row["n_images"] = m.get("n_images")
                row["vs_ga"] = m["imae"] / base["ga"]
                row["vs_scaffold"] = m["imae"] / base["scaffold"]
                row["vs_best_baseline"] = m["imae"] / best
                row["vs_sml"] = m["imae"] / base["sml"] if "sml" in base else float("nan")
                rows.append(row)
    return rows


def targets(rows: list[dict], iters: int) -> list[tuple[str, bool]]:
    """The issue's targets at 0 % reduction: (description, met)."""
    at0 = {(r["world"], r["method"]): r for r in rows if r["reduction"] == 0}
    vimd, vimd0 = f"vimd[{iters} it]", "vimd[0 it]"
    checks: list[tuple[str, bool]] = []
    for world in OUT_OF_DISTRIBUTION:
        v, ga = at0.get((world, vimd)), at0[(world, "ga")]
        if v is None:
            continue
        checks.append((f"{world}: VIMD iMAE <= 0.75x GA ({v['vs_ga']:.3f})", v["vs_ga"] <= 0.75))
        checks.append(
            (
                f"{world}: VIMD <= 0.85x best of GA/scaffolds ({v['vs_best_baseline']:.3f})",
                v["vs_best_baseline"] <= 0.85,
            )
        )
        if (world, "sml") in at0:
            checks.append((f"{world}: VIMD <= 0.92x SML ({v['vs_sml']:.3f})", v["vs_sml"] <= 0.92))
            s = at0[(world, "sml")]
            checks.append(
                (
                    f"{world}: SML <= 0.85x best of GA/scaffolds ({s['vs_best_baseline']:.3f})",
                    s["vs_best_baseline"] <= 0.85,
                )
            )
        ratio = v["imae"] / at0[(world, vimd0)]["imae"]
        checks.append((f"{world}: {iters} it <= 0.97x 0 it ({ratio:.3f})", ratio <= 0.97))
        worse = [k for k in METRICS if v[k] > ga[k]]
        checks.append((f"{world}: never worse than GA (worse in: {worse or 'none'})", not worse))
    for world in (IN_DISTRIBUTION, *OUT_OF_DISTRIBUTION):
        noisy = next(
            (r for (w, m), r in at0.items() if w == world and m.startswith(f"{vimd[:-1]}, poses")),
            None,
        )
        if noisy is not None and (world, vimd) in at0:
            ratio = noisy["imae"] / at0[(world, vimd)]["imae"]
            checks.append(
                (
                    f"{world}: perturbed poses ({POSE_NOISE[0]:g} m / {POSE_NOISE[1]:g} deg) "
                    f"make VIMD >= 1.03x worse ({ratio:.3f}): the poses matter",
                    ratio >= 1.03,
                )
            )
    v = at0.get((IN_DISTRIBUTION, vimd))
    if v is not None:
        checks.append(
            (f"{IN_DISTRIBUTION}: VIMD iMAE <= 0.6x GA ({v['vs_ga']:.3f})", v["vs_ga"] <= 0.6)
        )
    return checks


def write_report(out: Path, rows: list[dict], checks: list[tuple[str, bool]], info: str) -> None:
    cols = ["world", "reduction", "method", *METRICS, "vs_ga", "vs_scaffold"]
    cols += ["vs_best_baseline", "vs_sml"]
    with (out / "report.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*cols, "n_images"])
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        "# Accuracy benchmark",
        "",
        info,
        "",
        "MAE/RMSE mm, iMAE/iRMSE 1/km; ratios are iMAE ratios.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in rows:
        cells = [r["world"], str(r["reduction"]), r["method"]]
        cells += [f"{r[k]:.4f}" if "absrel" in k else f"{r[k]:.2f}" for k in METRICS]
        cells += [f"{r[k]:.3f}" for k in ("vs_ga", "vs_scaffold", "vs_best_baseline", "vs_sml")]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Targets (0 % reduction)", ""]
    lines += [f"- {'PASS' if ok else 'MISS'}: {text}" for text, ok in checks]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a dependency
        return
    at0 = [r for r in rows if r["reduction"] == 0]
    worlds = list(dict.fromkeys(r["world"] for r in at0))
    methods = list(dict.fromkeys(r["method"] for r in at0))
    fig, ax = plt.subplots(figsize=(8, 3.5))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        vals = [
            next((r["imae"] for r in at0 if r["world"] == w and r["method"] == m), 0)
            for w in worlds
        ]
        ax.bar([j + i * width for j in range(len(worlds))], vals, width, label=m)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(worlds))], worlds)
    ax.set_ylabel("iMAE (1/km), 0 % reduction")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "report.png", dpi=100)


# The results page's column labels of the methods that are not VIMD.
METHOD_LABELS = {
    "ga": "GA",
    "scaffold": "GA x scaffold",
    "scaffold_robust": "GA x robust scaffold",
    "sml": "SML",
}


def method_label(method: str) -> str:
    """The results page's column of a report method: ``vimd[3 it]`` -> ``VIMD 3 it``."""
    if method in METHOD_LABELS:
        return METHOD_LABELS[method]
    inner = re.fullmatch(r"vimd\[(.+)\]", method)
    return f"VIMD {inner.group(1)}" if inner else method


def _deployed_iters(methods: list[str]) -> int | None:
    """The largest K of the ``vimd[K it]`` methods (the deployed iteration count)."""
    ks = [int(m.group(1)) for x in methods if (m := re.fullmatch(r"vimd\[(\d+) it\]", x))]
    return max(ks) if ks else None


def accuracy_section(
    rows: list[dict], checks: list[tuple[str, bool]], stamp: results_page.Stamp
) -> str:
    """The accuracy section of docs/results.md: one iMAE table (world x reduction rows, one
    column per method, VIMD's ratios to GA and SML) and the targets."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    k = _deployed_iters(methods)
    vimd = f"vimd[{k} it]"
    header = ["world", "reduction %", *map(method_label, methods)]
    ratios = [b for b in ("ga", "sml") if vimd in methods and b in methods]
    header += [f"{method_label(vimd)} / {method_label(b)}" for b in ratios]
    imae = {(r["world"], int(r["reduction"]), r["method"]): float(r["imae"]) for r in rows}
    table = []
    for world, red in dict.fromkeys((r["world"], int(r["reduction"])) for r in rows):
        cells = [world, str(red)]
        cells += [
            f"{imae[(world, red, m)]:.2f}" if (world, red, m) in imae else "–" for m in methods
        ]
        for base in ratios:
            v, b = imae.get((world, red, vimd)), imae.get((world, red, base))
            cells.append(f"{v / b:.3f}" if v is not None and b else "–")
        table.append(cells)
    lines = [
        "## Accuracy on unseen worlds",
        "",
        stamp.text(),
        "",
        "iMAE in 1/km (lower is better) on the held-out sequences of the training world "
        f"(`{IN_DISTRIBUTION}`) and on worlds made with generator settings training never used "
        f"({', '.join(f'`{w}`' for w in OUT_OF_DISTRIBUTION)}), with 0 / 50 / 80 % of the VIO "
        "points removed. VIMD and SML are trained by `python train.py "
        "experiment=synthetic_benchmark` and evaluated from `checkpoints/last.ckpt`; the "
        "perturbed-pose pass runs at 0 % only. The six metrics of every row are in the run's "
        "`report.md`.",
        "",
        results_page.markdown_table(header, table, numeric=range(2, len(header))),
    ]
    if checks:
        lines += ["", "Targets (0 % reduction):", ""]
        lines += [f"- {'PASS' if ok else 'MISS'}: {text}" for text, ok in checks]
    return "\n".join(lines)


def read_report(out: Path) -> tuple[list[dict], list[tuple[str, bool]]]:
    """The rows of ``<out>/report.csv`` and the target checks of ``<out>/report.md``."""
    with (out / "report.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    checks: list[tuple[str, bool]] = []
    report = out / "report.md"
    if report.is_file():
        targets_part = report.read_text().split("## Targets", 1)[-1]
        for line in targets_part.splitlines():
            if m := re.fullmatch(r"- (PASS|MISS): (.+)", line.strip()):
                checks.append((m.group(2), m.group(1) == "PASS"))
    return rows, checks


def write_results_page(out: Path, page: Path = results_page.PAGE) -> Path:
    """Write docs/results.md's accuracy section from the benchmark output in ``out``."""
    rows, checks = read_report(out)
    stamp = results_page.Stamp.load(out / "stamp.json")
    return results_page.write_section("accuracy", accuracy_section(rows, checks, stamp), page)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "logs" / "bench_accuracy")
    parser.add_argument("--budget-min", type=float, default=45.0, help="training minutes per model")
    parser.add_argument("--models", default="vimd,sml", help="learned models to train/evaluate")
    parser.add_argument("--skip-train", action="store_true", help="reuse <out>/runs/<model>")
    parser.add_argument("--iters", type=int, default=3, help="VIMD iterations compared with 0")
    parser.add_argument("--train-arg", action="append", default=[], help="extra train.py override")
    parser.add_argument(
        "--reuse-evals", action="store_true", help="keep evaluations that already finished"
    )
    parser.add_argument(
        "--jobs", type=int, default=2, help="evaluations at once (1 thread each if > 1)"
    )
    parser.add_argument(
        "--train-jobs", type=int, default=1, help="trainings at once (1 thread each if > 1)"
    )
    parser.add_argument(
        "--write-results",
        type=Path,
        metavar="OUT",
        help="write the accuracy section of --results-page from the report in OUT, run nothing",
    )
    parser.add_argument("--results-page", type=Path, default=results_page.PAGE)
    args = parser.parse_args(argv)
    if args.write_results is not None:
        print(f"wrote {write_results_page(args.write_results.resolve(), args.results_page)}")
        return 0
    given = sys.argv[1:] if argv is None else argv
    stamp = results_page.Stamp.now(" ".join(["python benchmarks/bench_accuracy.py", *given]))
    global REUSE_EVALS
    REUSE_EVALS = args.reuse_evals
    os.environ.setdefault("WANDB_MODE", "offline")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, Path] = {}
    timings: list[str] = []
    models = [m for m in args.models.split(",") if m]
    threads = 1 if args.train_jobs > 1 else None
    if args.skip_train:
        runs = {m: out / "runs" / m / "checkpoints" / "last.ckpt" for m in models}
    else:
        with concurrent.futures.ThreadPoolExecutor(max_workers=args.train_jobs) as pool:
            futures = {
                m: pool.submit(train, m, out, args.budget_min, args.train_arg, threads)
                for m in models
            }
            for m, future in futures.items():
                run_dir, seconds = future.result()
                runs[m] = run_dir / "checkpoints" / "last.ckpt"
                timings.append(f"{m} trained in {seconds / 60:.1f} min")
                print(timings[-1], flush=True)
    rows = collect(out, runs, args.iters, args.jobs)
    checks = targets(rows, args.iters)
    info = (
        f"Training budget {args.budget_min:g} min per model on {os.cpu_count()} CPU cores "
        f"({'; '.join(timings) or 'reused runs'}); `{' '.join(sys.argv)}`."
    )
    write_report(out, rows, checks, info)
    stamp.save(out / "stamp.json")
    shipped = not args.train_arg and args.models == parser.get_default("models")
    if shipped and args.iters == parser.get_default("iters"):
        print(f"wrote {write_results_page(out, args.results_page)}")
    else:
        print(f"{args.results_page} not written (not the shipped recipe); --write-results {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
