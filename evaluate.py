"""Evaluate SPARQ against the baselines: python evaluate.py ckpt=PATH data.dir=DIR. See conf/evaluate.yaml."""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from sparq.evaluation.run import evaluate

    evaluate(cfg)


if __name__ == "__main__":
    main()
