"""results/bundle.py: which finished runs of the study enter the committed bundle."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bundle():
    spec = importlib.util.spec_from_file_location("bundle", ROOT / "results" / "bundle.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _finish(root: Path, job) -> None:
    from protocol.jobs import flag_values
    folder = job.folder(root)
    folder.mkdir(parents=True)
    args = {"algo": job.algo, "env": job.task, "seed": job.seed, "tag": job.tag, **flag_values(job.flags)}
    (folder / "config.json").write_text(json.dumps({"args": args}))
    (folder / "summary.json").write_text(json.dumps({"status": "finished", "budget_used": 1}))


def test_only_methods_whose_seeds_and_whose_bases_seeds_all_finished_enter_the_bundle(tmp_path):
    from protocol.studies import protocol_jobs
    bundle = _bundle()
    jobs, _ = protocol_jobs("small", None, ())
    by = lambda task, method: [j for j in jobs if (j.task, j.method) == (task, method)]   # noqa: E731
    assert len(by("CartPole-v1", "dqn")) == 10
    for j in by("CartPole-v1", "dqn") + by("CartPole-v1", "h-dqn+hp-only") + by("CartPole-v1", "h-dqn")[:9]:
        _finish(tmp_path, j)                    # DQN complete, HP only complete, H-DQN one seed short
    for j in by("Pendulum-v1", "sac")[:9] + by("Pendulum-v1", "h-sac"):
        _finish(tmp_path, j)                    # H-SAC complete, its base SAC one seed short
    got = {(f.parts[-3], f.parts[-2]) for f in bundle.finished_runs(tmp_path)}
    assert got == {("CartPole-v1", "dqn"), ("CartPole-v1", "h-dqn+hp-only")}
    assert len(bundle.finished_runs(tmp_path)) == 20
    partial = {(f.parts[-3], f.parts[-2]) for f in bundle.finished_runs(tmp_path, partial=True)}
    assert partial == got | {("CartPole-v1", "h-dqn"), ("Pendulum-v1", "sac"), ("Pendulum-v1", "h-sac")}
