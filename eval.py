"""Evaluate a checkpoint (or `model=ga`) on a test split.

`python eval.py ckpt_path=... data=void`
"""

import hydra
from omegaconf import DictConfig

from vimd.evaluate import evaluate


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
