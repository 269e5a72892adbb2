"""Generate a SPARQ dataset: python generate.py [overrides]. See docs/dataset.md."""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf", config_name="generate")
def main(cfg: DictConfig) -> None:
    from sparq.dataset.generate import generate

    summary = generate(cfg)
    print(f"job {summary['job']}/{summary['num_jobs']}: {summary['written']} shards written, "
          f"{summary['skipped']} complete already, {summary['samples_written']} samples "
          f"({summary['samples_per_s']} samples/s)")


if __name__ == "__main__":
    main()
