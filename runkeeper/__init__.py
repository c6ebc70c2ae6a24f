"""runkeeper: what every algorithm needs and the paper does not describe -- run folders and logs,
evaluation and early stopping, checkpoints and resumption, the non-finite guard, the audit log of
Sec. III-D, the command-line bridge, vector envs, the shared networks of Sec. IV-D, seeding and the
replay buffer.  It imports ``hp_hr`` and nothing else of this project: algorithms receive their task
from run.py and never look one up.
"""
