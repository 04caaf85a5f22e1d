"""Evaluations kept beside what they evaluated, and reused while nothing that decides them changed.

An evaluation of a trained run is its checkpoint's bytes and the settings that decide the
episodes (``eval``, ``env``, ``execution``), played out. :func:`checkpoint_episodes` keeps
its ``{task: episodes}`` in ``eval_episodes.json`` beside the checkpoint
(``eval_episodes_high_gain.json`` under ALOHA's stiffer controller) under the digest of
those inputs, and returns the kept episodes instead of playing them again while the digest
is the same; :func:`expert_episodes` does the same for the scripted expert, keyed by the
demonstrations' ``meta.json``. So ``evaluate.py``, ``compare.py`` and ``frontier.py`` share
their evaluations, and a recipe run again evaluates only what is new.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from autospeed_rl.eval import EpisodeResult, evaluate_checkpoint, evaluate_expert

__all__ = [
    "checkpoint_episodes",
    "controller_configs",
    "evaluation_inputs",
    "expert_episodes",
    "kept_episodes",
]

#: ``eval`` settings that deal the episodes out, or choose what else runs, without changing
#: them (the controller that plays is ``env.high_gain``).
_NOT_DECIDING = ("workers", "engine", "ray_address", "high_gain", "allow_incomplete")


def evaluation_inputs(cfg: DictConfig) -> dict:
    """What decides a config's evaluation episodes: its ``eval``, ``env`` and ``execution``
    settings, less those of ``_NOT_DECIDING``."""
    sections = ("eval", "env", "execution")
    inputs = {key: OmegaConf.to_container(cfg[key], resolve=True) for key in sections}
    for key in _NOT_DECIDING:
        del inputs["eval"][key]
    return inputs


def kept_episodes(
    path: str | Path, inputs: dict, evaluate: Callable[[], dict | None]
) -> dict[str, list[EpisodeResult]]:
    """``evaluate()``'s ``{task: episodes}`` (``{}`` for None), kept in ``path`` under the
    digest of ``inputs`` and read back instead of evaluating while the digest is the same.

    The file is written whole or not at all (a ``.partial`` file renamed over it), so a run
    stopped mid-evaluation leaves the previous evaluation, or none.
    """
    path = Path(path)
    key = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()
    if path.exists():
        kept = json.loads(path.read_text())
        if kept["key"] == key:
            return {t: [EpisodeResult(**r) for r in rs] for t, rs in kept["episodes"].items()}
    episodes = evaluate() or {}
    partial = path.with_suffix(".partial")
    episodes_json = {t: [r.to_dict() for r in rs] for t, rs in episodes.items()}
    partial.write_text(json.dumps({"key": key, "episodes": episodes_json}))
    partial.replace(path)
    return episodes


def _controller_suffix(cfg: DictConfig) -> str:
    return "_high_gain" if cfg.env.high_gain else ""


def controller_configs(cfg: DictConfig) -> dict[str, DictConfig]:
    """``{suffix: config}`` of each controller a recipe evaluates: ``{"": cfg}``, and with
    ``eval.high_gain`` (ALOHA) ``"_high_gain"``: ``cfg`` with ``env.high_gain`` set, the
    stiffer controller. The suffix names the results (``autospeed_high_gain``)."""
    configs = {"": cfg}
    if cfg.eval.high_gain:
        configs["_high_gain"] = OmegaConf.merge(cfg, {"env": {"high_gain": True}})
    return configs


def checkpoint_episodes(
    cfg: DictConfig, checkpoint: str | Path, *, progress: bool = True
) -> dict[str, list[EpisodeResult]]:
    """:func:`~autospeed_rl.eval.evaluate_checkpoint`, kept beside ``checkpoint`` in
    ``eval_episodes[_high_gain].json`` and reused while the checkpoint's bytes and
    :func:`evaluation_inputs` are the same."""
    checkpoint = Path(checkpoint)
    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    return kept_episodes(
        checkpoint.with_name(f"eval_episodes{_controller_suffix(cfg)}.json"),
        {"checkpoint": digest, **evaluation_inputs(cfg)},
        lambda: evaluate_checkpoint(cfg, checkpoint, progress=progress),
    )


def expert_episodes(
    cfg: DictConfig, meta: dict, data_dir: str | Path, keep_in: str | Path, *, progress: bool = True
) -> dict[str, list[EpisodeResult]]:
    """:func:`~autospeed_rl.eval.evaluate_expert` on the demonstrations of ``data_dir``
    (whose ``meta`` is given), kept in ``keep_in``'s ``expert_episodes[_high_gain].json``
    and reused while their ``meta.json`` and :func:`evaluation_inputs` are the same; ``{}``
    where there is no expert."""
    digest = hashlib.sha256((Path(data_dir) / "meta.json").read_bytes()).hexdigest()
    return kept_episodes(
        Path(keep_in) / f"expert_episodes{_controller_suffix(cfg)}.json",
        {"data": digest, **evaluation_inputs(cfg)},
        lambda: evaluate_expert(cfg, meta, progress=progress),
    )
