"""Evaluate a checkpoint (or `model=ga`) on a test split.

`python eval.py ckpt_path=... data=void`
"""

import os

import hydra
from omegaconf import DictConfig

from vimd.workflow.evaluate import evaluate
from vimd.workflow.runtime import run_cli


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    # A missing dataset or checkpoint: one line on stderr and exit status 2.
    run_cli(evaluate, cfg, "eval.py")


if __name__ == "__main__":
    # paths.root_dir (conf/paths/default.yaml): the directory the job was started from.
    os.environ.setdefault("VIMD_ROOT", os.getcwd())
    main()
