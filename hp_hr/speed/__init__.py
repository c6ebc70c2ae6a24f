"""The prior's speed path: not the method, a faster way to compute the same numbers.

The method is the numpy code of ``hp_hr`` (``subscores.py``, ``prior.py``, ``memory.py`` and
``PriorHook.raw`` in ``hooks.py``): it is what a run executes by default, and what a reader edits.
This folder holds a compiled copy of the same arithmetic -- ``fast.py`` (``CompiledPath``: the
per-decision and per-update stages, hashing each state once) and ``kernels.py`` (their numba loops)
-- that a run takes with ``--fast-prior`` (grids and benchmarks pass it).  Both give the same bits:
``tests/test_kernels.py`` holds them equal stage by stage and on real streams, and the golden runs
(``tests/golden/record.py --check``) run every H-case on both paths.  A change to the method is
therefore a change to the numpy code and, to keep ``--fast-prior`` equal to it, to ``kernels.py``.

Which path runs: ``--fast-prior`` (``runkeeper/cli.py``), unless the environment variable
``HPHR_KERNELS`` forces one for every run of the process (``numpy``: the reference; ``numba``: the
compiled path, as ``tests/mutations.py`` does for the kernels' mutations).  Any other value is refused.
"""
from __future__ import annotations

import os

#: the environment variable that forces a path, and what each of its values forces
ENV = "HPHR_KERNELS"
FORCED = {"numpy": False, "numba": True}


def forced() -> bool | None:
    """True (compiled) or False (numpy reference) where ``HPHR_KERNELS`` forces a path; None where it
    is unset or empty (``--fast-prior`` decides).  ``ValueError`` with one line for any other value."""
    value = os.environ.get(ENV, "").strip()
    if not value:
        return None
    if value.lower() not in FORCED:
        raise ValueError(f"{ENV}={value!r}: expected 'numpy' (force the numpy reference) or 'numba' (force the "
                         f"compiled path); unset it to let --fast-prior choose")
    return FORCED[value.lower()]


def available() -> bool:
    """Whether numba imports (the compiled path's one optional dependency); imports it."""
    from hp_hr.speed.kernels import AVAILABLE
    return AVAILABLE


def label(compiled: bool) -> str:
    """The path's name in a run's first line and its config.json."""
    return "compiled (numba)" if compiled else "numpy reference"
