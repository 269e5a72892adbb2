"""Export a trained SPARQ checkpoint to a runtime monitor bundle:
python export.py ckpt_path=PATH/epoch_xxx.ckpt out_dir=PATH/bundle [data_dir=DATASET]. See conf/export.yaml."""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="export")
def main(cfg: DictConfig) -> None:
    from callbacks.export import export_checkpoint

    print(export_checkpoint(cfg.ckpt_path, cfg.out_dir, cfg.get("data_dir"), cfg.export))


if __name__ == "__main__":
    main()
