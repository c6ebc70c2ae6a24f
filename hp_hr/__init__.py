"""hp_hr: the method of the paper, independent of any task and of how runs are kept -- the heuristic
policy prior (HP, Sec. III-A: sub-scores, the hashed experience memory behind them, the z-score, clip
and weights, the log-odds decomposition of Sec. III-D), the hook an algorithm calls at its sampling
line, the resampling draw for continuous actions, the potential and the shaping (HR, Sec. III-B) and
the schedules (Sec. III-C).  It imports nothing of this project outside ``hp_hr``.
"""
