"""Train SPARQ: python train.py [+experiment=NAME] [overrides]. See conf/train.yaml."""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    from sparq.models.train import train

    return train(cfg)  # the value a sweeper (hparams_search) optimises


if __name__ == "__main__":
    main()
