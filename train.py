"""Train a vimd model: `python train.py model=vimd data=void ablation=no_gru`."""

import hydra
from omegaconf import DictConfig

from vimd.train import train


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    return train(cfg)


if __name__ == "__main__":
    main()
