#!/usr/bin/env python
"""The compute floor of each benchmark case, and how far our training (and SB3's) is above it (issue 19).

    python bench/floor.py                               # the six cases below, 3 rounds each
    python bench/floor.py --cases ppo-CartPole --rounds 5
    python bench/floor.py --smoke                       # tiny budgets: checks that the script starts

The floor of a case is what no implementation of the algorithm can skip, per agent step, at the
case's own shapes (our resolved ``Args``: envs, batch sizes, epochs, update frequency; the task's
network), each part timed alone in a tight loop:

* env: one step of the task's env (its wrappers, without our predicate wrapper; resets included),
  actions drawn in advance;
* forward: one no-grad forward pass of the acting network on the batch of ``num_envs``
  observations, divided by ``num_envs`` (one decision per env step);
* update: forward, loss, backward and optimizer step on one batch of the algorithm's update
  (PPO: a minibatch, ``update_epochs`` passes over each sample; A2C: the whole rollout; DQN: the
  online net's forward and backward plus the target net's forward, one batch per ``train_freq``
  steps after ``learning_starts``; SAC: the critic step (actor and target critics on s' without
  grad) and the actor step, ``updates_per_step`` per step after ``learning_starts``, with the
  Polyak average; the temperature's one-scalar step is left out), divided over the steps it serves.

floor s/step = env + forward + update.  ours/floor = (CPU seconds per step of ``train``, timed as in
bench/throughput.py, evaluation excluded) / floor; SB3/floor the same for Stable-Baselines3 with our
hyperparameters (bench/throughput.py's ``sb3_model``), only where SB3 is installed (it is not in
requirements.txt) and the task uses the MLP (that mapping builds SB3's MLP policy).  The floor and
the runs alternate (floor, ours, SB3, floor, ours, SB3, ...); each round gives one ratio, and the
script prints the median and range over the rounds.  All times are CPU time of this process
(``time.process_time``), one torch thread.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from throughput import chosen_cases, median_range, our_run_args, print_machine, run_ours, run_sb3  # noqa: E402

torch.set_num_threads(1)

# name: (algo, env, budget, smoke budget, our flags)
CASES = {
    "ppo-CartPole": ("ppo", "CartPole-v1", 8 * 2048, 256, []),
    "dqn-CartPole": ("dqn", "CartPole-v1", 8_000, 400, ["--learning-starts", "1000"]),
    "sac-Pendulum": ("sac", "Pendulum-v1", 2_500, 300, ["--learning-starts", "500"]),
    "ppo-DoorKey": ("ppo", "MiniGrid-DoorKey-5x5", 2 * 2048, 256, []),
    "a2c-CartPole": ("a2c", "CartPole-v1", 16_000, 400, []),
    "a2c-DoorKey": ("a2c", "MiniGrid-DoorKey-5x5", 8_000, 400, []),
}
SMOKE_EXTRA = {"dqn": ["--learning-starts", "100"], "sac": ["--learning-starts", "100"],
               "ppo": ["--num-envs", "4", "--steps-per-update", "128"]}


def cpu_per_call(fn, calls: int, warm: int = 3) -> float:
    """CPU seconds per call of ``fn`` in a tight loop (after ``warm`` untimed calls)."""
    for _ in range(warm):
        fn()
    c0 = time.process_time()
    for _ in range(calls):
        fn()
    return (time.process_time() - c0) / calls


def env_step_seconds(task, steps: int) -> float:
    env = task.make_env(train=True, with_predicates=False)
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    it = iter(actions * 2)

    def step():
        _, _, term, trunc, _ = env.step(next(it))
        if term or trunc:
            env.reset()
    t = cpu_per_call(step, steps - 3)
    env.close()
    return t


def random_obs(space, n: int) -> torch.Tensor:
    rng = np.random.default_rng(0)
    if space.dtype == np.uint8:
        return torch.as_tensor(rng.integers(0, 256, size=(n,) + space.shape, dtype=np.uint8))
    return torch.as_tensor(rng.normal(size=(n,) + space.shape).astype(np.float32))


def adam(params):
    return torch.optim.Adam(params, lr=1e-4, fused=True)     # fused, as every algorithm's optimizer


class Parts:
    """The acting forward and the update of one case at its shapes.  The update is a list of
    (loss function, optimizer) steps, each run as loss -> zero_grad -> backward -> step, then
    ``after`` (SAC's Polyak average); bench/compile.py swaps the loss functions for compiled ones."""

    def __init__(self, forward, steps, per_step: float, n_envs: int, after=None):
        self.forward, self.steps, self.per_step, self.n_envs, self.after = forward, steps, per_step, n_envs, after

    def update(self, losses=None) -> None:
        for (loss_fn, opt), fn in zip(self.steps, losses or [s[0] for s in self.steps]):
            loss = fn()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if self.after is not None:
            self.after()


def make_parts(algo: str, args, task) -> Parts:
    """The acting network, the update's networks and batches of random inputs, at the case's shapes."""
    import importlib
    from runkeeper.networks import ActorCritic
    env = task.make_env(train=True, with_predicates=False)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    act_space.seed(0)                                  # the same random batch on every call (bench/compile.py)
    n = args.num_envs
    if algo in ("ppo", "a2c"):
        net = ActorCritic(obs_space, act_space, task.network)
        if algo == "ppo":
            b = args.minibatch_size
            per_step = args.update_epochs / b          # each sample passes update_epochs times, b at a time
        else:
            b = n * args.num_steps
            per_step = 1.0 / b
        o_act, o_upd = random_obs(obs_space, n), random_obs(obs_space, b)
        a_upd = torch.as_tensor(np.stack([act_space.sample() for _ in range(b)]))
        ret = torch.zeros(b)

        def forward():
            with torch.no_grad():
                net(o_act)

        def loss():
            head, v = net(o_upd)
            return -net.dist(head).log_prob(a_upd).mean() + F.mse_loss(v, ret)
        return Parts(forward, [(loss, adam(net.parameters()))], per_step, n)
    if algo == "dqn":
        dqn = importlib.import_module("algorithms.dqn")
        q, target = (dqn.QNetwork(obs_space, act_space.n, task.network) for _ in range(2))
        b = args.batch_size
        o_act, o_upd, o_next = random_obs(obs_space, n), random_obs(obs_space, b), random_obs(obs_space, b)
        a_upd = torch.as_tensor(np.random.default_rng(0).integers(0, act_space.n, size=b))
        per_step = (1 - args.learning_starts / args.total_steps) / args.train_freq

        def forward():
            with torch.no_grad():
                q(o_act)

        def loss():
            with torch.no_grad():
                y = target(o_next).max(dim=1).values
            return F.mse_loss(q(o_upd).gather(1, a_upd[:, None])[:, 0], y)
        return Parts(forward, [(loss, adam(q.parameters()))], per_step, n)
    if algo == "sac":
        sac = importlib.import_module("algorithms.sac")
        obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
        actor = sac.Actor(obs_space, act_space, task.network)
        qf, qt = sac.TwinQ(obs_dim, act_dim), sac.TwinQ(obs_dim, act_dim)
        b = args.batch_size
        o_act, o_upd, o_next = random_obs(obs_space, n), random_obs(obs_space, b), random_obs(obs_space, b)
        a_upd = torch.rand(b, act_dim)
        per_step = (1 - args.learning_starts / args.total_steps) * args.updates_per_step
        q_params, t_params = list(qf.parameters()), list(qt.parameters())

        def forward():
            with torch.no_grad():
                actor.sample(o_act, 1)

        def critic_loss():
            with torch.no_grad():
                next_a, next_logp = actor.sample(o_next, 1)
                y = torch.min(*qt(o_next, next_a[:, 0])) - 0.1 * next_logp[:, 0]
            q1, q2 = qf(o_upd, a_upd)
            return F.mse_loss(q1, y) + F.mse_loss(q2, y)

        def actor_loss():
            pi_a, logp = actor.sample(o_upd, 1)
            return (0.1 * logp[:, 0] - qf(o_upd, pi_a[:, 0]).min(dim=0).values).mean()

        def polyak():
            with torch.no_grad():
                torch._foreach_lerp_(t_params, q_params, 0.005)
        return Parts(forward, [(critic_loss, adam(qf.parameters())), (actor_loss, adam(actor.parameters()))],
                     per_step, n, after=polyak)
    raise ValueError(algo)


def parts(algo: str, args, task, calls: int) -> dict:
    """Seconds per agent step of the forward and the update parts at the case's shapes."""
    pt = make_parts(algo, args, task)
    return {"forward": cpu_per_call(pt.forward, calls * 4) / pt.n_envs,
            "update": cpu_per_call(pt.update, calls) * pt.per_step}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--rounds", type=int, default=3, help="rounds of (floor, ours, SB3) per case")
    p.add_argument("--scale", type=float, default=1.0, help="multiply every budget")
    p.add_argument("--smoke", action="store_true", help="tiny budgets, one round: checks the script starts")
    a = p.parse_args(argv)
    names = chosen_cases(p, a.cases, CASES)
    try:
        import stable_baselines3  # noqa: F401
        have_sb3 = True
    except ImportError:
        have_sb3 = False
    if a.smoke:                  # the two cheapest cases (tests/test_bench_smoke.py)
        a.rounds, names = 1, [c for c in names if c in ("ppo-CartPole", "dqn-CartPole")]
    m = print_machine("compute floor: env step + forward per decision + update per sample, vs training")
    print("# CPU seconds per agent step (time.process_time, one torch thread); ratios: median [range] over rounds")
    if not have_sb3:
        print("# SB3/floor: stable-baselines3 is not installed here (it is not in requirements.txt); left out")
    print(f"{'case':<14} {'steps':>7} {'env us':>8} {'fwd us':>8} {'upd us':>8} {'floor us':>9} {'ours us':>8} "
          f"{'ours/floor':>20} {'SB3/floor':>20}")
    with tempfile.TemporaryDirectory(prefix="hphr-floor-") as out:
        for name in names:
            algo, env, steps, smoke_steps, extra = CASES[name]
            if a.smoke:
                steps, extra = smoke_steps, SMOKE_EXTRA.get(algo, [])
            else:
                steps = max(int(steps * a.scale), 2048 if algo == "ppo" else 1)
            _, args, task = our_run_args(algo, env, 0, steps, extra, out)
            sb3_ok = have_sb3 and task.network == "mlp"
            calls = 5 if a.smoke else 60
            env_steps = 50 if a.smoke else 2000
            if not a.smoke:         # not timed: first-call set-up and lazy imports
                run_ours(algo, env, 0, smoke_steps, SMOKE_EXTRA.get(algo, []), out)
                if sb3_ok:
                    run_sb3(algo, our_run_args(algo, env, 0, smoke_steps, SMOKE_EXTRA.get(algo, []), out)[1],
                            task, 0, smoke_steps)
            rows = []
            for r in range(a.rounds):
                e = env_step_seconds(task, env_steps)
                f = parts(algo, args, task, calls)
                floor = e + f["forward"] + f["update"]
                o = run_ours(algo, env, 0, steps, extra, out)
                ours = o["cpu_seconds"] / o["steps"]
                sb3 = float("nan")
                if sb3_ok:
                    s = run_sb3(algo, args, task, 0, steps)
                    sb3 = s["cpu_seconds"] / s["steps"]
                rows.append((e, f["forward"], f["update"], floor, ours, sb3))
            v = np.array(rows)
            med = np.median(v, axis=0) * 1e6
            sb3_col = median_range(v[:, 5] / v[:, 3]) if sb3_ok else ("not installed" if not have_sb3 else
                                                                    "n/a (CNN)")
            print(f"{name:<14} {steps:>7,} {med[0]:>8.1f} {med[1]:>8.1f} {med[2]:>8.1f} {med[3]:>9.1f} "
                  f"{med[4]:>8.1f} {median_range(v[:, 4] / v[:, 3]):>20} {sb3_col:>20}")
            sys.stdout.flush()
    print(f"# load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
