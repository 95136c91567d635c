"""Learners: ours (``ppo``, the paper's) and the Stable-Baselines3 peers (``baselines``).

Every algorithm saves one file format (a torch file of tensors, the algorithm and the spec, read
with ``weights_only=True``); :func:`load_policy` reads any of them.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import BinaryIO

import torch

from services.learning import baselines, ppo


def load_policy(file: str | Path | BinaryIO) -> ppo.Policy | baselines.SB3Policy:
    """The policy saved at ``file`` (a path or a binary file object), whichever algorithm made it."""
    data = Path(file).read_bytes() if isinstance(file, (str, Path)) else file.read()
    algorithm = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)["algorithm"]
    if algorithm == "ppo":
        return ppo.Policy.load(io.BytesIO(data))
    return baselines.SB3Policy.load(io.BytesIO(data))
