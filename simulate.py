"""Closed-loop simulation with perception failures: python simulate.py ckpt=PATH [key=value ...]. See conf/simulate.yaml."""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="simulate")
def main(cfg: DictConfig) -> None:
    from sparq.evaluation.closed_loop.run import simulate

    simulate(cfg)


if __name__ == "__main__":
    main()
