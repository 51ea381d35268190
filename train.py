"""Train a vimd model: `python train.py model=vimd data=void ablation=no_gru`."""

import os

import hydra
from omegaconf import DictConfig

from vimd.workflow.runtime import run_cli
from vimd.workflow.train import train


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    # A missing dataset or a mistyped resume: one line on stderr and exit status 2.
    return run_cli(train, cfg, "train.py")


if __name__ == "__main__":
    # paths.root_dir (conf/paths/default.yaml): the directory the job was started from.
    os.environ.setdefault("VIMD_ROOT", os.getcwd())
    main()
