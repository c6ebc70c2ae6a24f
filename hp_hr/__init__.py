"""hp_hr: the method of the paper, independent of any task -- the heuristic policy prior (HP,
Sec. III-A), the potential and shaping (HR, Sec. III-B), schedules (Sec. III-C), the experience
memory behind the sub-scores, and the plumbing every algorithm shares (envs, evaluation, run folders).
"""
