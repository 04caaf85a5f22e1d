"""AutoSpeed for TorchRL: imitation policies that learn stage-adaptive motion speed.

Sub-packages mirror torchrl's: :mod:`autospeed_rl.transforms`, :mod:`autospeed_rl.modules`,
:mod:`autospeed_rl.objectives`; :mod:`autospeed_rl.retiming` holds the DCT maths.
"""

__version__ = "0.1.0"
