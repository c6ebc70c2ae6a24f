"""protocol/cost.py: the CPU-hours that --dry-run prints."""
import math

from protocol import cost
from protocol.jobs import Job
from protocol.grid import main as grid_main


def test_evaluations_count_the_first_the_intervals_and_the_last():
    assert cost.evaluations(50_000, 2_500) == 21                 # 0, 2500, ..., 50000
    assert cost.evaluations(1_000, 300) == 5                     # 0, 300, 600, 900 and the final 1000


def test_a_run_costs_its_training_and_its_evaluations():
    speed = {"train_cpu_s_per_step": 1e-3, "eval_cpu_s_per_episode": 0.5}
    assert math.isclose(cost.run_cpu_seconds(speed, 10_000, 5_000, 4), 10.0 + 3 * 4 * 0.5)
    assert math.isnan(cost.run_cpu_seconds(None, 10_000, 5_000, 4))


def test_the_summary_totals_what_is_measured_and_names_the_rest():
    a, b = Job("ppo", "T", 0), Job("h-ppo", "T", 0)
    lines = cost.summary_lines([(a, 7200.0), (b, float("nan"))], cores=(2, 4))
    assert lines[0].startswith("estimated CPU time: 2.0 CPU-hours for 1 runs (longest run 2.0 h)")
    assert "at least 2.0 h" in lines[1]                           # never less than the longest run
    assert "not measured" in lines[-1] and "T|h-ppo" in lines[-1]


def test_dry_run_prints_each_run_with_its_estimate(capsys, monkeypatch):
    monkeypatch.setattr(cost, "load_speeds", lambda path=cost.SPEEDS: {
        "CartPole-v1|dqn": {"train_cpu_s_per_step": 2e-3, "eval_cpu_s_per_episode": 0.1}})
    assert grid_main(["--protocol", "small", "--env", "CartPole-v1", "--algo", "dqn", "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    runs = [ln for ln in out if "--algo dqn" in ln]
    assert len(runs) == 10 and all(ln.endswith("# ~0.03 CPU-h") for ln in runs)   # 50k x 2 ms + 21 x 10 x 0.1 s
    assert any(ln.startswith("estimated CPU time: 0.3 CPU-hours for 10 runs") for ln in out)


def test_columns_pairs_leaves_the_extra_columns_for_later():
    from protocol.studies import protocol_jobs
    pairs, _ = protocol_jobs("small", (0,), (), columns="pairs")
    every, _ = protocol_jobs("small", (0,), ())
    assert {(j.task, j.method) for j in pairs} < {(j.task, j.method) for j in every}
    assert not any(j.tag or j.algo in ("pbrs-ppo", "rnd-ppo") for j in pairs)
    assert ("CartPole-v1", "h-dqn+hp-only") in {(j.task, j.method) for j in every}


def test_a_pair_without_a_plateau_at_the_task_budget_gets_its_own_in_the_small_protocol():
    """DoorKey-5x5's A2C pair runs 1M steps (its base learns only after ~540k), its PPO pair and
    PPO's extra columns 150k; evaluations every 5% of each budget."""
    from protocol.jobs import flag_values
    from protocol.studies import protocol_jobs
    jobs, _ = protocol_jobs("small", (0,), (), tasks=("MiniGrid-DoorKey-5x5",))
    got = {j.method: (int(flag_values(j.flags)["total_steps"]), int(flag_values(j.flags)["eval_every"])) for j in jobs}
    assert got["a2c"] == got["h-a2c"] == (1_000_000, 50_000)
    assert got["ppo"] == got["h-ppo"] == got["pbrs-ppo"] == got["h-ppo+hp-only"] == (150_000, 7_500)


def test_sokoban_runs_two_million_steps_and_no_a2c_pair_in_the_small_protocol():
    """Sokoban-7x7: flat at -6 (no box) for PPO, A2C and H-PPO at 300k; PPO learns from ~350k and
    levels off after ~1.35M (results/diagnosis/sokoban-budget), so every Sokoban run gets 2M. A2C
    and H-A2C stay at -6 up to 2M, so that pair is left out."""
    from protocol.jobs import flag_values
    from protocol.studies import protocol_jobs
    jobs, _ = protocol_jobs("small", (0,), (), tasks=("Sokoban-7x7",))
    got = {j.method: (int(flag_values(j.flags)["total_steps"]), int(flag_values(j.flags)["eval_every"])) for j in jobs}
    assert set(got) == {"ppo", "h-ppo", "pbrs-ppo", "h-ppo+hp-only"}
    assert set(got.values()) == {(2_000_000, 100_000)}


def test_dry_run_prices_the_rest_of_a_resumed_grid_from_its_finished_runs(tmp_path, capsys, monkeypatch):
    """A finished run shows its measured CPU time; the same method's other runs are priced at its
    measured rate (CPU s per step x budget) instead of speeds.json; a summary without cpu_s (older
    runs) is finished with its speeds.json estimate; the totals split finished from to-run."""
    import json
    from protocol.jobs import flag_values
    from protocol.studies import protocol_jobs
    monkeypatch.setattr(cost, "load_speeds", lambda path=cost.SPEEDS: {
        "CartPole-v1|dqn": {"train_cpu_s_per_step": 2e-3, "eval_cpu_s_per_episode": 0.1}})
    jobs, _ = protocol_jobs("small", (0, 7, 13), (), ("dqn",), ("CartPole-v1",))
    for job, summary in zip(jobs, ({"cpu_s": 720.0}, {})):
        folder = job.folder(tmp_path)
        folder.mkdir(parents=True)
        args = {"algo": job.algo, "env": job.task, "seed": job.seed, "tag": job.tag, **flag_values(job.flags)}
        (folder / "config.json").write_text(json.dumps({"args": args}))
        (folder / "summary.json").write_text(json.dumps({"status": "finished", "budget_used": 50_000, **summary}))
    assert grid_main(["--protocol", "small", "--env", "CartPole-v1", "--algo", "dqn", "--seeds", "0,7,13",
                      "--out", str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    runs = {int(ln.split("--seed ")[1].split()[0]): ln.split("    # ")[1] for ln in out if "--algo dqn" in ln}
    assert runs[0] == "finished, 0.20 CPU-h measured"
    assert runs[7] == "finished, no cpu_s recorded (~0.03 CPU-h by speeds.json)"
    assert runs[13] == "~0.20 CPU-h (rate of 1 finished run)"            # 720 s / 50k steps x 50k steps
    assert any(ln.startswith("estimated CPU time: 0.4 CPU-hours for 3 runs") for ln in out)
    assert ("finished: 2 runs, 0.2 CPU-hours measured (1 of them record it); to run: 1 runs, about 0.2 "
            "CPU-hours") in out


def test_an_interrupted_run_is_priced_by_the_share_it_has_left(tmp_path, monkeypatch):
    """A folder with a checkpoint continues from it: the estimate is scaled by 1 - last evaluation's
    step / budget; without a checkpoint (or with --fresh) the run starts over and costs it all."""
    from protocol.studies import protocol_jobs
    from runkeeper.checkpoint import CHECKPOINT_FILE
    monkeypatch.setattr(cost, "load_speeds", lambda path=cost.SPEEDS: {
        "CartPole-v1|dqn": {"train_cpu_s_per_step": 2e-3, "eval_cpu_s_per_episode": 0.1}})
    from predicates import registry
    tasks = {"CartPole-v1": registry.get_task("CartPole-v1")}
    jobs, _ = protocol_jobs("small", (0, 7), (), ("dqn",), ("CartPole-v1",))
    full = 50_000 * 2e-3 + 21 * 10 * 0.1
    for job in jobs:
        folder = job.folder(tmp_path)
        folder.mkdir(parents=True)
        (folder / "evals.csv").write_text("step,return_mean\n0,9.0\n2500,10.0\n12500,20.0\n")
    (jobs[0].folder(tmp_path) / CHECKPOINT_FILE).write_bytes(b"")
    assert cost.left_fraction(jobs[0].folder(tmp_path), 50_000) == 0.75
    assert cost.left_fraction(jobs[1].folder(tmp_path), 50_000) == 1.0          # no checkpoint: from scratch
    refresh = jobs[0].__class__(jobs[0].algo, jobs[0].task, jobs[0].seed, flags=jobs[0].flags + ("--fresh",))
    _, priced = cost.price(jobs + [refresh], tasks, tmp_path, lambda j: False)
    assert math.isclose(priced[jobs[0]][0], 0.75 * full) and priced[jobs[0]][1] == "25% done"
    assert math.isclose(priced[jobs[1]][0], full) and priced[jobs[1]][1] == ""
    assert math.isclose(priced[refresh][0], full)


def test_a_method_without_finished_runs_is_priced_by_the_task_s_measured_to_estimated_ratio(tmp_path, monkeypatch):
    """No finished run of h-dqn yet, but dqn's seed 0 took 6x what speeds.json says (another machine):
    h-dqn's runs are priced at speeds.json's estimate times that ratio; a task with no finished run
    keeps speeds.json's estimate as it is."""
    import json
    from predicates import registry
    from protocol.jobs import flag_values
    from protocol.studies import protocol_jobs
    speed = {"train_cpu_s_per_step": 2e-3, "eval_cpu_s_per_episode": 0.1}
    monkeypatch.setattr(cost, "load_speeds", lambda path=cost.SPEEDS: {
        "CartPole-v1|dqn": speed, "CartPole-v1|h-dqn": {**speed, "train_cpu_s_per_step": 3e-3},
        "Pendulum-v1|sac": speed})
    tasks = {t: registry.get_task(t) for t in ("CartPole-v1", "Pendulum-v1")}
    jobs, _ = protocol_jobs("small", (0,), (), ("dqn", "h-dqn", "sac"), tuple(tasks))
    base = next(j for j in jobs if j.method == "dqn")
    h = next(j for j in jobs if j.method == "h-dqn")
    sac = next(j for j in jobs if j.method == "sac")
    (base_est, h_est, sac_est), = [[e for _, e in cost.estimate([base, h, sac], tasks)]]
    folder = base.folder(tmp_path)
    folder.mkdir(parents=True)
    args = {"algo": base.algo, "env": base.task, "seed": 0, "tag": base.tag, **flag_values(base.flags)}
    (folder / "config.json").write_text(json.dumps({"args": args}))
    (folder / "summary.json").write_text(json.dumps({"status": "finished", "budget_used": 50_000,
                                                     "cpu_s": 6 * base_est}))
    done, priced = cost.price([base, h, sac], tasks, tmp_path, lambda j: j == base)
    assert math.isclose(done[base][0], 6 * base_est)
    assert math.isclose(priced[h][0], 6 * h_est) and priced[h][1].startswith("speeds.json x 6.00")
    assert math.isclose(priced[sac][0], sac_est) and priced[sac][1] == ""
    # --hours prices each job alone (runners.TimeLimit): the ratio comes from the folder, not the job list
    from protocol.runners import TimeLimit
    assert math.isclose(TimeLimit(1.0, tmp_path).cost_s(h), 6 * h_est)
