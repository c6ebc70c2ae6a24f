"""The grid runner on a fake algorithm command (a tiny script that writes a run folder in the format
of runkeeper/runlog.py), the protocol and ablation expansions, and one real tiny grid through run.py."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from protocol import grid, runners, studies, tuning
from protocol import jobs as grid_jobs
from runkeeper.cli import UsageError
from runkeeper.seeding import PAPER_SEEDS

REPO = Path(__file__).resolve().parents[1]

FAKE = textwrap.dedent('''
    """A stand-in for run.py: writes config.json, evals.csv and summary.json like runkeeper/runlog.py.
    Crashes when the seed is listed in $FAKE_CRASH_SEEDS; appends its call to <out>/calls.log."""
    import argparse, json, os, sys
    from pathlib import Path
    p = argparse.ArgumentParser()
    for f in ("--algo", "--env", "--out", "--tag"):
        p.add_argument(f, default="")
    p.add_argument("--seed", type=int)
    p.add_argument("--total-steps", type=int, default=100)
    p.add_argument("--beta0", type=float, default=None)
    p.add_argument("--lam", type=float, default=None)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--fresh", action="store_true")
    a, _ = p.parse_known_args()
    with open(Path(a.out) / "calls.log", "a") as fh:
        other = " (other)" if os.environ.get("FAKE_OTHER") else ""
        fh.write(f"{a.env} {a.algo} {a.tag} {a.seed} fresh={a.fresh}{other}\\n")
    if os.environ.get("FAKE_ALSO_SEED") not in (None, str(a.seed)):
        import subprocess                          # another process finishes a later run of the grid
        argv = sys.argv[1:]
        argv[argv.index("--seed") + 1] = os.environ["FAKE_ALSO_SEED"]
        env = {k: v for k, v in os.environ.items() if k != "FAKE_ALSO_SEED"}
        env["FAKE_OTHER"] = "1"
        subprocess.run([sys.executable, sys.argv[0], *argv], env=env, check=True)
    d = Path(a.out) / a.env / (a.algo + ("+" + a.tag if a.tag else "")) / f"seed{a.seed}"
    d.mkdir(parents=True, exist_ok=True)
    args = {"algo": a.algo, "env": a.env, "seed": a.seed, "tag": a.tag, "total_steps": a.total_steps,
            "beta0": a.beta0 if a.beta0 is not None else (0.6 if a.algo.startswith("h-") else 0.0),
            "lam": a.lam if a.lam is not None else (0.5 if a.algo.startswith("h-") else 0.0),
            "quiet": a.quiet, "fresh": a.fresh}
    (d / "config.json").write_text(json.dumps({"args": args, "task": {"name": a.env, "domain": "classic"}}))
    if str(a.seed) == os.environ.get("FAKE_KILL_GRID_SEED") and a.algo == "h-ppo":
        import signal
        os.kill(os.getppid(), signal.SIGKILL)     # the grid process itself dies, mid-grid
        sys.exit(9)
    if str(a.seed) == os.environ.get("FAKE_ORPHAN_SEED"):
        import signal
        (Path(a.out) / "orphan.pid").write_text(str(os.getpid()))
        parent = os.getppid()
        os.kill(parent, signal.SIGKILL)           # the grid dies; this run goes on and prints a lot
        while os.getppid() == parent:
            pass
        for k in range(2000):
            print(f"progress line {k} " + "x" * 60, flush=True)
    if str(a.seed) == os.environ.get("FAKE_TERM_SEED"):
        import signal
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGTERM])
        os.kill(os.getppid(), signal.SIGTERM)     # someone stops the grid while this run is going
        got = signal.sigtimedwait([signal.SIGTERM], 60)
        with open(Path(a.out) / "calls.log", "a") as fh:
            fh.write(f"seed {a.seed}: {'SIGTERM' if got else 'no signal'}\\n")
        sys.exit(143)                              # unfinished: no summary.json, like run.py's checkpoint exit
    if str(a.seed) == os.environ.get("FAKE_INT_SEED"):
        import signal
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT, signal.SIGTERM])
        os.killpg(os.getpgid(0), signal.SIGINT)   # Ctrl-C in the grid's terminal: the grid and its runs
        got = signal.sigtimedwait([signal.SIGTERM], 20)
        with open(Path(a.out) / "calls.log", "a") as fh:
            fh.write(f"seed {a.seed}: {'SIGTERM' if got else 'no signal'}\\n")
        sys.exit(130)                              # unfinished: no summary.json, like run.py's checkpoint exit
    if str(a.seed) in os.environ.get("FAKE_CRASH_SEEDS", "").split(","):
        print("Traceback (most recent call last):\\nRuntimeError: fake crash on purpose", file=sys.stderr)
        sys.exit(3)
    speed = 2.0 if a.algo.startswith("h-") else 1.0
    n = 11
    with open(d / "evals.csv", "w") as fh:
        fh.write("step,return_mean,return_std,episodes,beta,wall_s\\n")
        for i in range(n):
            step = a.total_steps * i // (n - 1)
            fh.write(f"{step},{min(1.0, speed * i / (n - 1)) + 0.01 * (a.seed % 5)},0.0,1,0.0,0.1\\n")
    (d / "summary.json").write_text(json.dumps({"status": "finished", "final_score": 1.0, "budget": a.total_steps,
        "budget_used": a.total_steps, "early_stopped": False, "wall_s": 0.1, "evaluations": n,
        "algo": a.algo, "task": a.env, "seed": a.seed}))
''')


@pytest.fixture()
def fake(tmp_path):
    path = tmp_path / "fake_run.py"
    path.write_text(FAKE)
    return path


def calls(out: Path) -> list[str]:
    f = out / "calls.log"
    return f.read_text().splitlines() if f.exists() else []


def grid_main(fake, out, *extra):
    return grid.main(["--algo", "ppo,h-ppo", "--env", "TaskA,TaskB", "--seeds", "0,7,13", "--workers", "2",
                      "--out", str(out), "--entry", str(fake), "--total-steps", "100", *extra])


def test_grid_runs_every_job_once_and_resumes(fake, tmp_path):
    out = tmp_path / "runs"
    out.mkdir()
    assert grid_main(fake, out) == 0
    first = calls(out)
    assert len(first) == 2 * 2 * 3 and len(set(first)) == 12
    for task in ("TaskA", "TaskB"):
        for algo in ("ppo", "h-ppo"):
            for s in (0, 7, 13):
                assert (out / task / algo / f"seed{s}" / "summary.json").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"] == {"finished": 12, "skipped": 0, "failed": 0, "deferred": 0}
    assert {"versions", "git_commit", "machine", "command", "seeds"} <= set(manifest)
    assert manifest["seeds"] == [0, 7, 13]
    # the second invocation skips everything and starts nothing
    assert grid_main(fake, out) == 0
    assert calls(out) == first
    assert json.loads((out / "manifest.json").read_text())["counts"]["skipped"] == 12


def test_killed_grid_finishes_what_is_missing_and_duplicates_nothing(fake, tmp_path, monkeypatch):
    out = tmp_path / "runs"
    out.mkdir()
    monkeypatch.setenv("FAKE_CRASH_SEEDS", "7")       # the seed-7 runs die midway (config.json, no summary)
    assert grid_main(fake, out) == 1
    assert len(calls(out)) == 12
    assert not (out / "TaskA" / "ppo" / "seed7" / "summary.json").exists()
    assert (out / "TaskA" / "ppo" / "seed7" / "config.json").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    failed = [r for r in manifest["runs"] if r["status"] == "failed"]
    assert len(failed) == 4 and all("fake crash on purpose" in r["error"] for r in failed)
    assert all(Path(r["log"]).exists() for r in failed)
    # a run folder left half-written by a kill (no summary.json) is run again too
    monkeypatch.delenv("FAKE_CRASH_SEEDS")
    (out / "TaskB" / "h-ppo" / "seed0" / "summary.json").unlink()
    assert grid_main(fake, out) == 0
    again = calls(out)[12:]
    assert sorted(again) == sorted({"TaskA ppo  7 fresh=False", "TaskA h-ppo  7 fresh=False", "TaskB ppo  7 fresh=False",
                                    "TaskB h-ppo  7 fresh=False", "TaskB h-ppo  0 fresh=False"})
    runs = list(out.glob("*/*/seed*/summary.json"))
    assert len(runs) == 12


def test_grid_process_killed_midway_then_restarted(fake, tmp_path):
    out = tmp_path / "runs"
    out.mkdir()
    code = ("import sys; from protocol import grid; sys.exit(grid.main(sys.argv[1:]))")
    args = [sys.executable, "-c", code, "--algo", "ppo,h-ppo", "--env", "T", "--seeds", "0,7,13", "--workers", "1",
            "--out", str(out), "--entry", str(fake)]
    env = {**__import__("os").environ, "FAKE_KILL_GRID_SEED": "7"}
    killed = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert killed.returncode == -9
    # ppo 0, 7, 13 and h-ppo 0 finished; h-ppo 7 was killed with the grid; h-ppo 13 never started
    assert len(list(out.glob("T/*/seed*/summary.json"))) == 4
    assert (out / "T" / "h-ppo" / "seed7" / "config.json").exists()
    env.pop("FAKE_KILL_GRID_SEED")
    again = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "4 already finished, 2 to run" in again.stdout
    assert len(list(out.glob("T/*/seed*/summary.json"))) == 6
    done = [c for c in calls(out) if c.startswith("T h-ppo") or c.startswith("T ppo")]
    assert sorted(done) == sorted([f"T ppo  {s} fresh=False" for s in (0, 7, 13)]
                                  + [f"T h-ppo  {s} fresh=False" for s in (0, 7, 7, 13)])   # only h-ppo 7 twice


def test_changed_config_is_run_again_fresh(fake, tmp_path):
    out = tmp_path / "runs"
    out.mkdir()
    args = ["--algo", "ppo", "--env", "T", "--seeds", "0", "--out", str(out), "--entry", str(fake), "--workers", "1"]
    assert grid.main(args + ["--total-steps", "100"]) == 0
    assert grid.main(args + ["--total-steps", "100"]) == 0
    assert len(calls(out)) == 1
    assert grid.main(args + ["--total-steps", "200"]) == 0
    assert calls(out)[-1] == "T ppo  0 fresh=True"
    cfg = json.loads((out / "T" / "ppo" / "seed0" / "config.json").read_text())
    assert cfg["args"]["total_steps"] == 200


def test_an_unfinished_run_of_another_configuration_is_started_over_fresh(fake, tmp_path, monkeypatch):
    """A killed run of the old budget left config.json (and a checkpoint) but no summary.json: run.py
    refuses to continue a checkpoint with other settings, so the grid passes --fresh. (Before, it
    launched the run without --fresh, and it failed the same way at every grid run.)"""
    out = tmp_path / "runs"
    out.mkdir()
    args = ["--algo", "ppo", "--env", "T", "--seeds", "0", "--out", str(out), "--entry", str(fake), "--workers", "1"]
    monkeypatch.setenv("FAKE_CRASH_SEEDS", "0")
    assert grid.main(args) == 1                                   # crashed: config.json, no summary.json
    monkeypatch.delenv("FAKE_CRASH_SEEDS")
    assert grid_jobs.done_status(grid_jobs.Job("ppo", "T", 0, "", ()), out) == (False, "no summary.json")
    assert grid.main(args + ["--total-steps", "200"]) == 0
    assert calls(out) == ["T ppo  0 fresh=False", "T ppo  0 fresh=True"]


def test_a_finished_run_with_an_unreadable_config_is_run_again_fresh(fake, tmp_path):
    """run.py refuses a folder holding a finished run unless --fresh: the grid says --fresh whenever it
    cannot tell the configuration is the same."""
    out = tmp_path / "runs"
    out.mkdir()
    args = ["--algo", "ppo", "--env", "T", "--seeds", "0", "--out", str(out), "--entry", str(fake), "--workers", "1"]
    assert grid.main(args) == 0
    (out / "T" / "ppo" / "seed0" / "config.json").write_text("{cut short")
    assert grid.main(args) == 0
    assert calls(out) == ["T ppo  0 fresh=False", "T ppo  0 fresh=True"]


def test_a_run_finished_by_another_process_after_planning_is_skipped_not_run(fake, tmp_path, monkeypatch):
    """Two grids (or a grid and a hand-started run) share a runs folder: a job whose run another
    process finished while the grid was busy is skipped when its turn comes. (Before, the grid
    launched it, run.py refused the finished folder, and the grid reported a failure.)"""
    out = tmp_path / "runs"
    out.mkdir()
    monkeypatch.setenv("FAKE_ALSO_SEED", "7")
    args = ["--algo", "ppo", "--env", "T", "--seeds", "0,7", "--out", str(out), "--entry", str(fake), "--workers", "1"]
    assert grid.main(args) == 0
    assert calls(out) == ["T ppo  0 fresh=False", "T ppo  7 fresh=False (other)"]   # the grid did not run 7
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"] == {"failed": 0, "finished": 1, "skipped": 1, "deferred": 0}, manifest["counts"]
    assert grid_jobs.done_status(grid_jobs.Job("ppo", "T", 7, "", ()), out) == (True, "")


def test_a_failed_run_is_run_again_fresh(fake, tmp_path):
    """summary.json status 'failed' (or unreadable) is not a finished run: run.py would refuse the
    folder without --fresh, so the grid starts it over with --fresh."""
    out = tmp_path / "runs"
    out.mkdir()
    args = ["--algo", "ppo", "--env", "T", "--seeds", "0,7", "--out", str(out), "--entry", str(fake), "--workers", "1"]
    assert grid.main(args) == 0
    summary = out / "T" / "ppo" / "seed0" / "summary.json"
    summary.write_text(json.dumps({**json.loads(summary.read_text()), "status": "failed", "reason": "disk full"}))
    (out / "T" / "ppo" / "seed7" / "summary.json").write_text("[not json")
    job = grid_jobs.Job("ppo", "T", 0, "", ())
    assert grid_jobs.done_status(job, out) == (False, "failed earlier (disk full)")
    assert grid.main(args) == 0
    assert sorted(calls(out)[2:]) == ["T ppo  0 fresh=True", "T ppo  7 fresh=True"]
    assert json.loads(summary.read_text())["status"] == "finished"


def grid_process(fake, tmp_path, seeds: str) -> tuple[Path, list[str]]:
    """A runs folder and the command line of a grid of ppo on task T run in a process of its own."""
    out = tmp_path / "runs"
    out.mkdir()
    code = "import sys; from protocol import grid; sys.exit(grid.main(sys.argv[1:]))"
    return out, [sys.executable, "-c", code, "--algo", "ppo", "--env", "T", "--seeds", seeds, "--workers", "1",
                 "--out", str(out), "--entry", str(fake)]


def test_a_run_outlives_its_killed_grid_without_a_broken_pipe(fake, tmp_path):
    """The runs write to files, not to the grid's pipes: a SIGKILLed grid does not take its running
    runs down with a BrokenPipeError at their next print (they were marked failed that way)."""
    import select
    out, args = grid_process(fake, tmp_path, "5")
    env = {**os.environ, "FAKE_ORPHAN_SEED": "5"}
    killed = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert killed.returncode == -9
    pid = int((out / "orphan.pid").read_text())
    try:
        fd = os.pidfd_open(pid)            # wait for a process that is not our child
    except ProcessLookupError:
        pass                                             # it has ended already
    else:
        assert select.select([fd], [], [], 60)[0], "the orphaned run did not end within 60 s"
        os.close(fd)
    assert json.loads((out / "T" / "ppo" / "seed5" / "summary.json").read_text())["status"] == "finished"


def test_sigterm_to_the_grid_stops_its_runs_unfinished_and_the_same_command_continues(fake, tmp_path):
    out, args = grid_process(fake, tmp_path, "3")
    env = {**os.environ, "FAKE_TERM_SEED": "3"}
    stopped = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert stopped.returncode == 128 + 15, stopped.stdout + stopped.stderr
    assert "SIGTERM: 1 running run(s) stopped with a checkpoint" in stopped.stderr
    assert "seed 3: SIGTERM" in calls(out)
    env.pop("FAKE_TERM_SEED")
    again = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "0 already finished, 1 to run" in again.stdout
    assert calls(out)[-1] == "T ppo  3 fresh=False"


def test_ctrl_c_stops_the_grid_as_sigterm_does_and_the_same_command_continues(fake, tmp_path):
    """Ctrl-C (SIGINT to the grid's process group) while seed 6 runs: the running run is told to stop
    with a checkpoint, the queued seed 7 never starts, the grid exits 130 without a traceback; the
    same command then continues seed 6 (not --fresh) and runs seed 7."""
    out, args = grid_process(fake, tmp_path, "5,6,7")
    env = {**os.environ, "FAKE_INT_SEED": "6"}
    stopped = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120,
                             start_new_session=True)         # its own process group, as a terminal gives it
    assert stopped.returncode == 128 + 2, stopped.stdout + stopped.stderr
    assert "Traceback" not in stopped.stderr
    assert calls(out) == ["T ppo  5 fresh=False", "T ppo  6 fresh=False", "seed 6: SIGTERM"]
    assert not (out / "T" / "ppo" / "seed7").exists()
    env.pop("FAKE_INT_SEED")
    again = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "1 already finished, 2 to run" in again.stdout
    assert sorted(calls(out)[3:]) == ["T ppo  6 fresh=False", "T ppo  7 fresh=False"]


def test_a_grid_being_stopped_starts_no_further_run(tmp_path, monkeypatch):
    """SIGTERM to a grid stops its running runs; a worker thread freed by one of them must not start
    the next queued run (it did: that run outlived the grid, orphaned). The handler sets the flag
    under the lock that starting a run takes."""
    import signal
    import threading

    class Exited(Exception):
        pass

    def no_exit(code):
        raise Exited(code)

    monkeypatch.setattr(runners, "_STOPPING", threading.Event())
    monkeypatch.setattr(runners.os, "_exit", no_exit)
    with pytest.raises(Exited):
        runners._pass_signal_on(signal.SIGTERM, None)
    marker = tmp_path / "started"
    rc, _, err, _ = runners.execute_command([sys.executable, "-c", f"open({str(marker)!r}, 'w').close()"], str(tmp_path))
    assert rc == runners.STOPPED_RC and "not started" in err
    assert not marker.exists()


def test_the_old_flag_name_lr_counts_as_learning_rate(tmp_path):
    assert grid_jobs.flag_values(["--lr", "1e-3", "--no-autotune"]) == {"learning_rate": "1e-3", "autotune": False}
    job = grid_jobs.Job("sac", "Pendulum-v1", 0, "", ("--learning-rate", "0.001"))
    folder = job.folder(tmp_path)
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps({"status": "finished"}))
    old = {"algo": "sac", "env": "Pendulum-v1", "seed": 0, "tag": "", "lr": 0.001}       # before the rename
    (folder / "config.json").write_text(json.dumps({"args": old}))
    assert grid_jobs.done_status(job, tmp_path) == (True, "")


def test_the_grid_runs_the_compiled_prior_and_a_run_from_before_the_flag_counts_as_done(tmp_path):
    """Every run a grid starts gets --fast-prior (before its own flags, so --no-fast-prior among them
    wins), and the flag changes no number: a finished run whose config.json has no fast_prior key
    (made before the flag existed), or the other path's value, is done, not run again."""
    job = grid.Job("h-ppo", "CartPole-v1", 0, "", ("--total-steps", "100"))
    cmd = job.command(tmp_path)
    assert cmd.count("--fast-prior") == 1 and cmd.index("--fast-prior") < cmd.index("--total-steps")
    folder = job.folder(tmp_path)
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps({"status": "finished"}))
    old = {"algo": "h-ppo", "env": "CartPole-v1", "seed": 0, "tag": "", "total_steps": 100}
    for config in (old, {**old, "fast_prior": False}, {**old, "fast_prior": True}):
        (folder / "config.json").write_text(json.dumps({"args": config}))
        for flags in (job.flags, job.flags + ("--no-fast-prior",), job.flags + ("--fast-prior",)):
            assert grid.done_status(grid.Job("h-ppo", "CartPole-v1", 0, "", flags), tmp_path) == (True, ""), config
    (folder / "config.json").write_text(json.dumps({"args": {**old, "total_steps": 200}}))
    assert grid.done_status(job, tmp_path)[0] is False                   # a real change is still seen


def test_a_misspelt_algorithm_or_a_negative_seed_stops_the_grid_before_it_starts(tmp_path):
    with pytest.raises(UsageError, match="did you mean 'h-ppo'"):
        grid.main(["--algo", "ppo,h-pppo", "--env", "T", "--out", str(tmp_path / "runs")])
    with pytest.raises(UsageError, match="--seeds"):
        grid.main(["--algo", "ppo", "--env", "T", "--seeds", "0,-7", "--out", str(tmp_path / "runs")])
    assert not (tmp_path / "runs").exists()


def test_crashing_run_is_reported_and_others_finish(fake, tmp_path, monkeypatch, capsys):
    out = tmp_path / "runs"
    out.mkdir()
    monkeypatch.setenv("FAKE_CRASH_SEEDS", "13")
    rc = grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--seeds", "0,13", "--out", str(out), "--entry", str(fake),
                    "--workers", "2"])
    text = capsys.readouterr().out
    assert rc == 1
    assert "FAILED ppo T seed 13" in text and "fake crash on purpose" in text
    assert (out / "T" / "ppo" / "seed0" / "summary.json").exists()
    assert (out / "T" / "h-ppo" / "seed0" / "summary.json").exists()


def test_flag_values_and_same():
    v = grid_jobs.flag_values(["--total-steps", "100", "--no-early-stop", "--beta0=0.25", "--eta", "-1", "--early-x"])
    assert v == {"total_steps": "100", "early_stop": False, "beta0": "0.25", "eta": "-1", "early_x": True}
    assert grid_jobs._same("100", 100) and grid_jobs._same("0.25", 0.25) and not grid_jobs._same(False, 0)
    assert grid_jobs._same("cpu", "cpu") and not grid_jobs._same("1e-4", 0.001)


def test_ablation_and_seed_expansion():
    assert grid_jobs.parse_seeds("paper") == tuple(PAPER_SEEDS)
    assert grid_jobs.parse_seeds("0,7") == (0, 7)
    with pytest.raises(UsageError, match="--seeds"):
        grid_jobs.parse_seeds("a,b")
    jobs = studies.expand(["ppo", "h-ppo"], ["T"], [0], ("--total-steps", "10"),
                       ["hp-only", "hr-only", "none", "beta-grid", "lambda-grid", "drops", "stress"])
    tags = {j.method: j.flags for j in jobs}
    assert tags["h-ppo+hp-only"][-2:] == ("--lam", "0")
    assert tags["h-ppo+hr-only"][-2:] == ("--beta0", "0")
    assert tags["h-ppo+none"][-4:] == ("--beta0", "0", "--lam", "0")
    assert {m for m in tags if "+beta" in m} == {f"h-ppo+beta{b}" for b in ("0.25", "0.5", "0.75", "1")}
    assert {m for m in tags if "+lam" in m} == {f"h-ppo+lam{b}" for b in ("0.25", "0.5", "0.75", "1")}
    assert tags["h-ppo+drop-dana"][-2:] == ("--drop", "dana")
    assert tags["h-ppo+corrupt25"][-2:] == ("--corrupt", "0.25")
    assert not any(m.startswith("ppo+") for m in tags)           # base algorithms have no ablations
    assert len(jobs) == 2 + 3 + 4 + 4 + 4 + 1
    with pytest.raises(UsageError, match="--ablation"):
        grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--ablation", "nope"])


def test_bad_grid_input():
    with pytest.raises(UsageError, match="--seed"):
        grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--seed", "3"])
    with pytest.raises(UsageError, match="--env"):
        grid.main(["--algo", "ppo,h-ppo"])
    with pytest.raises(UsageError, match="--workers"):
        grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--workers", "0"])
    for hours in ("-1", "nan", "inf"):
        with pytest.raises(UsageError, match="--hours"):
            grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--hours", hours])


def run_py_main(argv):
    """run.py's main in this process: its return code, or the code it exits with."""
    spec = importlib.util.spec_from_file_location("run_py", REPO / "run.py")
    run_py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_py)
    try:
        return run_py.main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.mark.parametrize("flag,value", [("--algo", "ppo,"), ("--algo", "ppo,,h-ppo"), ("--env", "T,"),
                                        ("--ablation", "hp-only,")])
def test_an_empty_name_in_a_list_is_refused_before_anything_runs(fake, tmp_path, flag, value):
    argv = {"--algo": "ppo,h-ppo", "--env": "T", flag: value}
    with pytest.raises(UsageError, match=flag):
        grid.main([*(x for kv in argv.items() for x in kv), "--out", str(tmp_path / "runs"), "--entry", str(fake)])
    assert not (tmp_path / "runs").exists()
    assert run_py_main(["--algo", "ppo,", "--env", "CartPole-v1", "--out", str(tmp_path / "runs")]) == 2
    assert not (tmp_path / "runs").exists()


def test_a_grid_only_flag_makes_a_grid_of_one_algorithm(tmp_path, capsys):
    """--ablation or --dry-run with one algorithm and no --seeds is a grid (it was refused as an
    unrecognized argument of the single run); so is --env with several tasks."""
    out = str(tmp_path / "runs")
    assert run_py_main(["--algo", "h-ppo", "--env", "CartPole-v1", "--ablation", "beta-grid", "--dry-run",
                        "--out", out]) == 0
    assert capsys.readouterr().out.count("--algo h-ppo --env CartPole-v1") == 1 + 4     # the run and its 4 betas
    assert run_py_main(["--algo", "ppo", "--env", "CartPole-v1", "--dry-run", "--out", out]) == 0
    assert capsys.readouterr().out.count("--algo ppo --env CartPole-v1 --seed 0") == 1
    assert run_py_main(["--algo", "ppo", "--env", "CartPole-v1,MiniGrid-DoorKey-5x5", "--dry-run", "--out", out]) == 0
    assert capsys.readouterr().out.count("--algo ppo --env ") == 2
    assert run_py_main(["--algo", "ppo", "--env", "Acrobot-v1", "--dry-run", "--out", out]) == 0   # a gymnasium id
    assert capsys.readouterr().out.count("--algo ppo --env Acrobot-v1") == 1
    assert not (tmp_path / "runs").exists()


def test_an_unknown_task_in_a_list_is_named_alone(tmp_path, capsys):
    assert run_py_main(["--algo", "ppo", "--env", "CartPole-v1,NoSuchTask", "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "'NoSuchTask'" in err and "CartPole-v1,NoSuchTask" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("extra", [["--algo", "ppo"], ["--env", "T"], ["--dry-run"], ["--seeds", "0,7"],
                                   ["--total-steps", "100"]])
def test_the_report_refuses_the_grid_flags_it_would_ignore(tmp_path, extra):
    from test_endpoints import write_run
    out = tmp_path / "runs"
    for algo in ("ppo", "h-ppo"):                           # runs to report on
        write_run(out, "T", algo, 0, [0, 50, 100], [0.0, 0.5, 1.0])
    with pytest.raises(UsageError, match=extra[0]):
        grid.main(["--report", str(out), "--report-out", str(tmp_path / "report"), *extra])
    assert not (tmp_path / "report").exists()


def test_local_workers_are_bounded_by_the_cores_and_ray_is_not(fake, tmp_path):
    many = str(grid.MAX_WORKERS_PER_CORE * (os.cpu_count() or 1) + 1)
    args = ["--algo", "ppo", "--env", "T", "--out", str(tmp_path / "runs"), "--entry", str(fake), "--workers", many]
    with pytest.raises(UsageError, match="--workers"):
        grid.main(args)
    assert not (tmp_path / "runs").exists()
    assert grid.main(["--algo", "ppo", "--env", "CartPole-v1", "--out", str(tmp_path / "runs"), "--workers", many,
                      "--backend", "ray", "--dry-run"]) == 0


def test_hours_starts_only_the_runs_that_end_in_time_and_the_same_command_starts_the_rest(fake, tmp_path,
                                                                                         monkeypatch, capsys):
    """--hours: a run whose estimate would end after the limit is not started but deferred (exit 0,
    counted in the manifest); the same command without the limit, or a later grid, runs just those."""
    out = tmp_path / "runs"
    out.mkdir()
    monkeypatch.setattr(runners.TimeLimit, "cost_s", lambda self, job: 1e7 if job.seed == 7 else 1.0)
    assert grid_main(fake, out, "--hours", "1") == 0
    assert {c.split()[2] for c in calls(out)} == {"0", "13"} and len(calls(out)) == 8
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"] == {"finished": 8, "skipped": 0, "failed": 0, "deferred": 4}
    assert manifest["hours"] == 1.0
    assert {r["seed"] for r in manifest["runs"] if r["status"] == "deferred"} == {7}
    assert "4 deferred (would not end within --hours 1" in capsys.readouterr().out
    assert grid_main(fake, out) == 0
    assert sorted(c.split()[2] for c in calls(out)[8:]) == ["7"] * 4


def test_the_time_limit_prices_each_run_when_it_would_start(tmp_path, monkeypatch):
    """A run starts only if now + its estimate is within the limit (so a short run can still fill
    the end); one nothing prices starts; the estimate takes runs that finished since the grid began."""
    import math
    from protocol import cost
    from protocol.jobs import flag_values
    from protocol.studies import protocol_jobs
    jobs, _ = protocol_jobs("small", (0, 7, 13), (), ("dqn",), ("CartPole-v1",))
    now = [0.0]
    limit = runners.TimeLimit(1.0, tmp_path, clock=lambda: now[0])
    costs = {0: 3000.0, 7: 3000.0, 13: 500.0}
    monkeypatch.setattr(limit, "cost_s", lambda job: costs.get(job.seed, math.nan))
    assert limit.fits(jobs[0])
    now[0] = 3000.0
    assert not limit.fits(jobs[1]) and limit.fits(jobs[2])          # 3000 + 500 <= 3600
    assert limit.fits(grid_jobs.Job("dqn", "CartPole-v1", 21, flags=jobs[0].flags))   # unpriced: starts
    monkeypatch.undo()
    monkeypatch.setattr(cost, "load_speeds", lambda path=cost.SPEEDS: {
        "CartPole-v1|dqn": {"train_cpu_s_per_step": 2e-3, "eval_cpu_s_per_episode": 0.1}})
    fresh = runners.TimeLimit(1.0, tmp_path)
    assert math.isclose(fresh.cost_s(jobs[1]), 50_000 * 2e-3 + 21 * 10 * 0.1)   # by speeds.json
    folder = jobs[0].folder(tmp_path)                 # seed 0 finishes meanwhile, at 720 CPU s
    folder.mkdir(parents=True)
    args = {"algo": "dqn", "env": "CartPole-v1", "seed": 0, "tag": "", **flag_values(jobs[0].flags)}
    (folder / "config.json").write_text(json.dumps({"args": args}))
    (folder / "summary.json").write_text(json.dumps({"status": "finished", "budget_used": 50_000, "cpu_s": 720.0}))
    assert math.isclose(fresh.cost_s(jobs[1]), 720.0)
    alone = runners.TimeLimit(1.0, tmp_path)                  # priced alone: seed 0's finished run gives the rate
    assert math.isclose(alone.cost_s(jobs[1]), 720.0)
    assert math.isnan(runners.TimeLimit(1.0, tmp_path).cost_s(grid_jobs.Job("ppo", "NoSuchTask", 0)))


def test_paper_protocol_expansion(capsys):
    from predicates import registry
    jobs, _ = studies.protocol_jobs("paper", None, ())
    tasks = registry.paper_task_names()
    assert {j.task for j in jobs} == set(tasks)
    assert {j.seed for j in jobs} == set(PAPER_SEEDS)
    for t in tasks:
        pairs = registry.get_task(t).paper_pairs
        methods = {j.algo for j in jobs if j.task == t}
        assert {m for p in pairs for m in p} <= methods
        if any(b == "ppo" for b, _ in pairs):
            assert {"pbrs-ppo", "rnd-ppo"} <= methods
    assert all("--early-stop" in j.flags and "--total-steps" not in j.flags for j in jobs)
    assert len(jobs) == len({(j.task, j.method, j.seed) for j in jobs})
    # the dry run prints one run.py command per job
    assert grid.main(["--protocol", "paper", "--env", tasks[0], "--dry-run"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len([ln for ln in lines if "run.py" in ln]) == len([j for j in jobs if j.task == tasks[0]])


def test_quick_protocol_expansion():
    jobs, notes = studies.protocol_jobs("quick", None, ())
    assert {j.seed for j in jobs} == set(studies.QUICK_SEEDS)
    assert all("--total-steps" in j.flags and "--no-early-stop" in j.flags for j in jobs)
    assert {"ppo", "h-ppo"} <= {j.algo for j in jobs if j.task == "CartPole-v1"}


def test_unseen_protocol_runs_both_readings_of_each_seed_at_the_small_studys_flags():
    jobs, _ = studies.protocol_jobs("unseen", None, ())
    assert len(jobs) == len(studies.UNSEEN_TASKS) * len(studies.UNSEEN_SEEDS) * 2
    for task, algo in studies.UNSEEN_TASKS.items():
        mine = [j for j in jobs if j.task == task]
        assert {j.algo for j in mine} == {algo}
        # seed by seed, both readings of a seed side by side, each tagged by its reading
        assert [(j.seed, j.tag) for j in mine] == [(s, r) for s in studies.UNSEEN_SEEDS for r in ("zero", "shrink")]
        for j in mine:
            assert j.flags == studies.small_flags(task, algo) + ("--unseen", j.tag)
    assert min(studies.UNSEEN_SEEDS) == studies.POWERED_SEED_START      # the powered runs' first seeds


def test_ray_backend_missing_gives_the_pip_line(fake, tmp_path, monkeypatch):
    if importlib.util.find_spec("ray") is not None:
        pytest.skip("ray is installed; see test_ray_backend_runs_two_tiny_runs")
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(UsageError, match=r"pip install ray=="):
        grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--out", str(tmp_path), "--entry", str(fake), "--backend", "ray"])


def test_ray_backend_runs_two_tiny_runs(fake, tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (pip install " + runners.RAY_PIN + ")")
    out = tmp_path / "runs"
    out.mkdir()
    assert grid.main(["--algo", "ppo,h-ppo", "--env", "T", "--seeds", "0", "--out", str(out), "--entry", str(fake),
                      "--backend", "ray", "--workers", "2"]) == 0
    assert len(list(out.glob("*/*/seed*/summary.json"))) == 2


def test_ray_backend_skips_a_run_another_process_finished_meanwhile(fake, tmp_path, monkeypatch):
    """As the local pool: a Ray task whose run was finished by someone else since the grid planned
    it does not launch it again (whatever order Ray runs the two tasks in)."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install " + runners.RAY_PIN + ")")
    if ray.is_initialized():         # started by an earlier test with more CPUs: the two tasks would race
        ray.shutdown()
    out = tmp_path / "runs"
    out.mkdir()
    monkeypatch.setenv("FAKE_ALSO_SEED", "7")
    assert grid.main(["--algo", "ppo", "--env", "T", "--seeds", "0,7", "--out", str(out), "--entry", str(fake),
                      "--backend", "ray", "--workers", "1"]) == 0
    got = calls(out)
    if "T ppo  7 fresh=False (other)" in got:      # the grid must not have run seed 7 after that
        assert got[got.index("T ppo  7 fresh=False (other)") + 1:] == [], got


def test_tuning_selects_by_median_steps_reduction(fake, tmp_path):
    out = tmp_path / "runs"
    (out / "tune").mkdir(parents=True)
    assert grid.main(["--algo", "h-ppo", "--env", "T", "--tune", "--out", str(out), "--entry", str(fake),
                      "--workers", "2", "--total-steps", "100", "--tune-base", "beta0=0;lam=0"]) == 0
    rec = json.loads((out / "tune" / "tuning.json").read_text())
    (choice,) = rec["choices"]
    assert choice["seeds"] == list(tuning.TUNE_SEEDS) and not set(tuning.TUNE_SEEDS) & set(PAPER_SEEDS)
    assert len(choice["candidates"]) == 16
    best = max(c["reduction_pct"] for c in choice["candidates"])
    assert choice["chosen"]["reduction_pct"] == best > 0
    # the baseline's own knobs went through the same seeds and budget; its defaults were a candidate
    (base,) = rec["baseline_choices"]
    assert base["algo"] == "ppo" and [c["candidate"] for c in base["candidates"]] == ["ppo", "ppo+tune-beta00-lam0"]
    assert base["seeds"] == list(tuning.TUNE_SEEDS)
    with pytest.raises(UsageError, match="--tune-base"):
        tuning.parse_knobs("lr")


def test_real_tiny_grid_through_run_py(tmp_path):
    if importlib.util.find_spec("algorithms.ppo") is None:
        pytest.skip("algorithms/ppo.py is not written yet")
    out = tmp_path / "runs"
    cmd = [sys.executable, "run.py", "--algo", "ppo,h-ppo", "--env", "CartPole-v1", "--seeds", "0", "--workers", "2",
           "--total-steps", "256", "--steps-per-update", "128", "--eval-every", "128", "--eval-episodes", "1",
           "--out", str(out)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert len(list(out.glob("CartPole-v1/*/seed0/summary.json"))) == 2
    from hp_hr.speed import available
    config = json.loads((out / "CartPole-v1" / "h-ppo" / "seed0" / "config.json").read_text())
    assert config["args"]["fast_prior"] is available()      # the grid's runs take the compiled prior
    res2 = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res2.returncode == 0 and "2 already finished, 0 to run" in res2.stdout
    rep = subprocess.run([sys.executable, "run.py", "--report", str(out)], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert rep.returncode == 0, rep.stderr
    assert (out / "report" / "per_run.csv").exists() and (out / "report" / "overhead.md").exists()


# --------------------------------------------------------------------------------------------
# The stress test's corruption (protocol/corrupt.py, Sec. VIII-A)
# --------------------------------------------------------------------------------------------

def test_corrupt_predicates_inverts_a_seeded_subset():
    import numpy as np

    from protocol.corrupt import CorruptedPredicates, corrupt_predicates, n_corrupted
    from hp_hr.potential import PredicateSet

    class Four(PredicateSet):
        names = ("a", "b", "c", "d")
        has_lookahead = True

        def psi(self, env, obs, info):
            return np.array([0.1, 0.2, 0.3, 0.4])

        def violation(self, env, obs, info, action):
            return True

        def lookahead(self, env):
            return {"reward": np.zeros(2), "psi_next": np.array([[0.1, 0.2, 0.3, 0.4]] * 2), "violation": np.ones(2, bool)}

    assert [n_corrupted(j, 0.25) for j in (0, 1, 2, 4, 8, 10)] == [0, 1, 1, 1, 2, 3]
    make = corrupt_predicates(Four, 0.25, seed=7)
    p1, p2 = make(), make()
    assert p1.corrupted == p2.corrupted and len(p1.corrupted) == 1        # same subset for every env
    j = Four.names.index(p1.corrupted[0])
    psi = p1.psi(None, None, {})
    expect = np.array([0.1, 0.2, 0.3, 0.4])
    expect[j] = 1 - expect[j]
    np.testing.assert_allclose(psi, expect)
    np.testing.assert_allclose(p1.lookahead(None)["psi_next"], [expect, expect])
    assert p1.violation(None, None, {}, 0) is True                           # safety predicates untouched
    picks = {CorruptedPredicates(Four(), 0.25, s).corrupted for s in range(20)}
    assert len(picks) > 1                                                    # the seed chooses
    assert CorruptedPredicates(Four(), 0.0, 0).corrupted == ()
    with pytest.raises(ValueError, match="--corrupt"):
        corrupt_predicates(Four, 1.5, 0)


def test_corrupted_cartpole_potential_through_the_wrapper():
    import numpy as np

    from protocol.corrupt import corrupt_predicates
    from predicates.registry import get_task

    task = get_task("CartPole-v1")
    clean = task.make_env()
    bad = task.make_env()
    bad = type(bad)(bad.env, corrupt_predicates(task.predicates, 0.25, seed=0)(), None)
    _, info_c = clean.reset(seed=3)
    _, info_b = bad.reset(seed=3)
    flipped = np.isclose(info_b["psi"], 1 - info_c["psi"])
    assert flipped.sum() == 1 and np.isclose(info_b["psi"][~flipped], info_c["psi"][~flipped]).all()
    assert 0.0 <= info_b["phi"] <= 1.0


def test_tune_dry_run_lists_the_grid_on_held_out_seeds_and_runs_nothing(tmp_path, capsys):
    assert grid.main(["--algo", "ppo,h-ppo", "--env", "CartPole-v1", "--tune", "--dry-run",
                      "--out", str(tmp_path)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "run.py" in ln]
    h_runs = [ln for ln in lines if "--algo h-ppo" in ln]
    assert len(h_runs) == 4 * 4 * 2                 # beta0 x lambda grid x 2 held-out seeds
    assert len(lines) - len(h_runs) == 2            # and the baseline on the same seeds
    assert all("--seed 1 " in ln or "--seed 2 " in ln for ln in lines)
    assert not any(tmp_path.iterdir())


def test_report_family_reaches_the_report(tmp_path, monkeypatch):
    from protocol import grid, report
    seen = {}
    monkeypatch.setattr(report, "main", lambda runs, out=None, family="paper": seen.update(family=family) or 0)
    assert grid.main(["--report", str(tmp_path), "--report-family", "full"]) == 0
    assert seen == {"family": "full"}
    assert grid.main(["--report", str(tmp_path)]) == 0 and seen == {"family": "paper"}


def test_progress_line_gives_the_final_score_and_the_time_left(tmp_path):
    """A grid's line per finished run: its final score (summary.json) and the time the rest will take."""
    from protocol.jobs import Job
    from protocol.runners import Outcome, _eta_s, _progress_line
    job = Job("ppo", "CartPole-v1", 3)
    folder = job.folder(tmp_path)
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text('{"status": "finished", "final_score": 123.456}')
    done = [Outcome(job, "finished", 0, 100.0), Outcome(Job("ppo", "CartPole-v1", 4), "skipped"),
            Outcome(Job("ppo", "CartPole-v1", 5), "finished", 0, 300.0)]
    eta = _eta_s(done, 10, workers=2)
    assert eta == pytest.approx(7 * 200.0 / 2)                # 7 left, 200 s a run, two at a time
    line = _progress_line(3, 10, done[0], tmp_path, eta)
    assert "final score 123.5" in line and "about 11m40s left" in line
    assert _eta_s(done[1:2], 10, 2) is None                   # nothing has run yet: no guess
    assert "left" not in _progress_line(10, 10, done[0], tmp_path, 5.0)
