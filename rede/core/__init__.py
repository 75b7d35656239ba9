"""The core layer: what every other part of REDE-Sim builds on, importing only the standard
library, numpy and yaml (OpenCV and scipy load inside the few functions that need them, on
first use).

- :mod:`rede.core.errors`: :class:`UserError`, the one-line error for the user's own input;
- :mod:`rede.core.config`: stage dataclasses from YAML (type-checked) and the command line;
- :mod:`rede.core.atomic`: write to a temporary name, then rename;
- :mod:`rede.core.bop`: the BOP data set format, read and written (models, scene files,
  depth and mask PNGs; :mod:`rede.core.png` writes the PNGs);
- :mod:`rede.core.jsonio`: strict JSON out of numpy-laden results, written atomically;
- :mod:`rede.core.ycb`: the YCB-Video object table and the YCB folder layout;
- :mod:`rede.core.transforms`: rigid transforms, projection and back-projection;
- :mod:`rede.core.logs`: the logging set-up and progress bars;
- :mod:`rede.core.memory`: the C allocator told to keep freed memory for reuse (training).

It sits in ``rede/`` because the estimator, which users run on their own robot's frames,
needs it and nothing else of the project: ``import rede.api`` loads neither PyBullet, nor
pyrender, nor Gymnasium. ``sim`` and ``datagen`` import it; it imports none of them.
"""
from rede.core.errors import UserError

__all__ = ["UserError"]
