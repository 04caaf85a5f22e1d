"""Recipe configs: an omegaconf YAML file plus dotted ``key=value`` overrides."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from omegaconf import DictConfig, OmegaConf

__all__ = ["REQUIRED_KEYS", "load_config"]

#: Keys every recipe reads; a config without one of them is rejected up front.
REQUIRED_KEYS = (
    "env.name",
    "data.source",
    "data.dir",
    "train.steps",
    "eval.episodes",
    "eval.seed",
    "seed",
    "out_dir",
)


def load_config(argv: Sequence[str] | None = None, *, description: str = "") -> DictConfig:
    """Parses ``--config FILE [key=value ...]`` into a resolved, validated config.

    Examples:
        >>> cfg = load_config(["--config", "recipes/configs/metaworld_quick.yaml", "train.steps=5"])
        >>> cfg.train.steps
        5
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--config", required=True, help="an omegaconf YAML file")
    parser.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    args = parser.parse_args(argv)
    bad = [o for o in args.overrides if "=" not in o]
    if bad:
        parser.error(f"overrides must be key=value, got {bad}")
    cfg = OmegaConf.merge(OmegaConf.load(args.config), OmegaConf.from_dotlist(args.overrides))
    missing = [key for key in REQUIRED_KEYS if OmegaConf.select(cfg, key) is None]
    if missing:
        raise ValueError(f"{args.config}: the config lacks {missing}.")
    OmegaConf.resolve(cfg)
    return cfg
