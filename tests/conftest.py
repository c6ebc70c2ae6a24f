"""Test-wide settings: one torch thread (steady on small machines) and Box2D's SWIG warnings
silenced (turning them into errors crashes Box2D)."""
import os
import sys
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message=r".*(SwigPy|swigvarlink|builtin type).*", category=DeprecationWarning)
