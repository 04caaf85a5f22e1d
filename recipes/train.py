"""Train one method on the demonstrations: vanilla (ratios [1.0]) or AutoSpeed.

    python recipes/train.py --config recipes/configs/metaworld_quick.yaml method=autospeed \
        [key=value ...]

Collects the demonstrations first if they are not there (``data.source`` metaworld or
aloha); ``data.source=imported`` trains on what ``recipes/import_data.py`` wrote to
``data.dir``. Writes ``<out_dir>/<method>/``: ``checkpoint.pt``
(``torch.load(weights_only=True)``; a rerun resumes from it), CSV logs.
"""

from pathlib import Path

from autospeed_rl.config import load_config
from autospeed_rl.experiment import prepare_demonstrations, train

# ---- config ----------------------------------------------------------------------------
cfg = load_config(description=__doc__.splitlines()[0])
method = cfg.method

# ---- data --------------------------------------------------------------------------------
rows, meta = prepare_demonstrations(cfg)

# ---- train -------------------------------------------------------------------------------
checkpoint = train(cfg, method, rows, meta, Path(cfg.out_dir) / method)
print(f"{method}: {checkpoint}")
