"""One helper that seeds every random stream a run uses (Sec. IV-A "Seeds", V-C)."""
from __future__ import annotations

import os
import random

import numpy as np
import torch

#: the ten evaluation seeds the paper lists (Sec. V-C), in ascending order
PAPER_SEEDS = tuple(sorted({999, 207, 123, 84, 63, 42, 21, 13, 7, 0}))


def seed_everything(seed: int, deterministic: bool = True) -> np.random.Generator:
    """Seed python, numpy and torch (CPU and CUDA), and ask torch for deterministic kernels.

    Envs are seeded through their first ``reset(seed=...)`` and ``action_space.seed`` by
    ``runkeeper.envs.make_vector_env``.  Returns a numpy generator for the caller's own draws.
    """
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
        torch.use_deterministic_algorithms(True, warn_only=True)
    return np.random.default_rng(seed)
