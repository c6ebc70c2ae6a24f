#!/usr/bin/env python
"""The one entry point: train one run, a grid of runs, or write the report.

    python run.py --algo h-dqn --env Pong-RAM                      # one run at the paper's budget
    python run.py --algo ppo --env CartPole-v1 --total-steps 20000 # a quick one
    python run.py --help                                           # every algorithm and task

Bad input exits with status 2 and one line that names the argument (runkeeper/cli.py: UsageError).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import NoReturn

os.environ.setdefault("OMP_NUM_THREADS", "1")   # one thread unless --threads says otherwise

from hp_hr.variants import VARIANTS  # noqa: E402

# algorithm name -> the module that implements it (H-variants share their base file)
ALGOS = {name: v.module for name, v in VARIANTS.items()}


def usage_exit(message: str) -> NoReturn:
    print(f"run.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def _epilog(grid_flags: bool = False) -> str:
    """The algorithms and tasks; without --algo also the grid, report and explain flags."""
    from predicates.registry import all_tasks
    lines = ["algorithms: " + " ".join(ALGOS)]
    if grid_flags:
        lines.append("  run.py --algo ALGO --help lists that algorithm's own flags (e.g. --learning-rate, --gamma)")
    lines += ["", "tasks:"]
    for name, t in all_tasks().items():
        lines.append(f"  {name:<26} {t.action:<10} budget {t.budget:>9,} steps  algos: {' '.join(t.algos)}"
                     + (f"  [{t.note}]" if t.note else ""))
    lines.append("  (any other registered gymnasium id with array observations also runs, with Phi = 0;"
                 " MiniGrid ids get the full-grid RGB view)")
    if grid_flags:
        from protocol.grid import _parser
        lines += ["", "grids of runs, the protocol and the report (--algo a,b or --seeds, --protocol, --report;"
                  " any other flag is passed to every run):"]
        for action in _parser()._actions:
            if action.option_strings and action.help not in (None, argparse.SUPPRESS) and "-h" not in action.option_strings:
                lines.append(f"  {', '.join(action.option_strings):<22} {action.help}")
        lines += ["", "the audit trail in words (Sec. III-D):",
                  "  --explain RUN_DIR [--step N | --last K]",
                  "", "play a run's final networks again:", "  --watch RUN_DIR [--episodes N] [--capture-video] [--explain]",
                  "", "rerun a run's flags (those given beside it override them):", "  --config RUN_DIR/config.json"]
    return "\n".join(lines)


def load_algorithm(name: str):
    if name not in ALGOS:
        import difflib
        close = difflib.get_close_matches(name, list(ALGOS), n=1)
        usage_exit(f"--algo: unknown algorithm {name!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
                   + f"; choose one of {', '.join(ALGOS)}")
    try:
        return importlib.import_module(ALGOS[name])
    except ModuleNotFoundError as exc:
        if exc.name == ALGOS[name]:
            usage_exit(f"--algo {name}: {ALGOS[name].replace('.', '/')}.py is not written yet")
        if exc.name and exc.name.split(".")[0] not in ("algorithms", "hp_hr", "predicates", "envs"):
            usage_exit(f"--algo {name}: the optional dependency {exc.name!r} is missing; pip install -r requirements.txt")
        raise


def explain_main(argv: list[str]) -> int:
    """``run.py --explain RUN_DIR [--step N | --last K]``: the audit trail in words (Sec. III-D);
    ``--html [--episode K] [--html-out FILE]``: one traced episode as a page (runkeeper/explain_view.py)."""
    from runkeeper.audit import explain
    from runkeeper.cli import UsageError
    parser = argparse.ArgumentParser(prog="run.py --explain")
    parser.add_argument("--explain", required=True, metavar="RUN_DIR", help="a run folder with audit.jsonl")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--step", type=int, help="the records nearest this training step")
    group.add_argument("--last", type=int, default=None, help="the last K records (default 10)")
    group.add_argument("--html", action="store_true", help="write a page for one traced episode (trace.jsonl)")
    parser.add_argument("--episode", type=int, default=None, help="with --html: the traced episode (default the first with beta_t > 0)")
    parser.add_argument("--html-out", default=None, metavar="FILE", help="with --html: where (default RUN_DIR/explain.html)")
    ns = parser.parse_args(argv)
    if ns.last is not None and ns.last <= 0:
        usage_exit(f"--last: must be a positive number of records, got {ns.last}")
    if ns.step is not None and ns.step < 0:
        usage_exit(f"--step: must be a training step >= 0, got {ns.step}")
    if ns.html:
        from runkeeper.explain_view import TraceError, write_html
        try:
            path, episode, n = write_html(ns.explain, ns.html_out, ns.episode)
        except (TraceError, OSError) as exc:
            usage_exit(str(exc))
        print(f"wrote {path}: traced episode {episode}, {n} decisions")
        return 0
    if ns.episode is not None or ns.html_out is not None:
        usage_exit("--episode/--html-out: only with --html")
    try:
        lines = explain(ns.explain, step=ns.step, last=ns.last)
    except (FileNotFoundError, UsageError) as exc:
        usage_exit(str(exc))
    print("\n".join(lines))
    return 0


def watch_main(argv: list[str]) -> int:
    """``run.py --watch RUN_DIR [--episodes N] [--capture-video]``: play a run's final networks
    (model.pt, or an unfinished run's checkpoint.pt) with its evaluation policy (runkeeper/watch.py)."""
    import types

    from predicates.registry import TaskError, get_task
    from runkeeper.cli import UsageError
    from runkeeper.track import check_capture
    from runkeeper.watch import WatchError, explain_episode, load_model, read_config, watch
    parser = argparse.ArgumentParser(prog="run.py --watch")
    parser.add_argument("--watch", required=True, metavar="RUN_DIR", help="a run folder (or its model.pt / checkpoint.pt)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to play (default 1)")
    parser.add_argument("--capture-video", action="store_true", help="film each episode into RUN_DIR/videos-watch/")
    parser.add_argument("--explain", action="store_true", help="trace the first episode for the explain page "
                        "(h-a2c, h-ppo, h-dqn): RUN_DIR/watch-explain/explain.html")
    ns = parser.parse_args(argv)
    if ns.episodes <= 0:
        usage_exit(f"--episodes: must be a positive number of episodes, got {ns.episodes}")
    from pathlib import Path
    folder = Path(ns.watch)
    try:
        config = read_config(folder if folder.is_dir() else folder.parent)
        _, step, name = load_model(folder)
        task = get_task(str(config["args"].get("env", "")))
        check_capture(types.SimpleNamespace(capture_video=ns.capture_video), task)
        explained = explain_episode(folder, task) if ns.explain else None     # refused before any video
        returns = watch(folder, ns.episodes, ns.capture_video, task)
    except (WatchError, TaskError, UsageError) as exc:
        usage_exit(str(exc))
    args = config["args"]
    for k, ret in enumerate(returns):
        print(f"episode {k}: return {ret:.2f}")
    print(f"{args.get('algo')} on {task.name}, seed {args.get('seed')}: {name} at step {step}, evaluation policy; "
          f"mean return {sum(returns) / len(returns):.2f} over {len(returns)} episodes"
          + (f"; videos in {(folder if folder.is_dir() else folder.parent) / 'videos-watch'}" if ns.capture_video else ""))
    if explained is not None:
        page, n, beta = explained
        print(f"wrote {page}: episode 0 traced, {n} decisions, the prior's terms at the run's final beta_t = {beta:.4f}"
              " (the evaluation policy's argmax ignores them)")
    return 0


def resolve_task(args, task):
    """The task with the user's own predicate set swapped in (``--predicates``) and/or a seeded
    fraction of its predicates corrupted (``--corrupt``, the stress test of Sec. VIII-A)."""
    import dataclasses as dc

    from runkeeper.cli import UsageError
    if args.predicates:
        from hp_hr.potential import load_predicates
        try:
            cls = load_predicates(args.predicates)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        task = dc.replace(task, predicates=cls, default_alpha=None,
                          note=(task.note + "; " if task.note else "") + f"predicates from {args.predicates}")
    if args.corrupt:
        if not 0.0 < args.corrupt <= 1.0:
            raise UsageError(f"--corrupt: expected a fraction in (0, 1], got {args.corrupt}")
        if not task.predicate_names:
            raise UsageError(f"--corrupt: {task.name} has no predicates to corrupt")
        from protocol.corrupt import corrupt_predicates
        factory = corrupt_predicates(task.predicates, args.corrupt, args.seed)
        task = dc.replace(task, predicates=factory, note=(task.note + "; " if task.note else "")
                          + f"corrupted (inverted) predicates: {', '.join(factory().corrupted)}")
    return task


def load_task(name: str, get_task):
    """``get_task(name)``, with a gymnasium id whose package is not installed (``--env HalfCheetah-v5``
    without MuJoCo) turned into one line naming it (``UsageError``)."""
    import gymnasium as gym

    from runkeeper.cli import UsageError
    try:
        return get_task(name)
    except (ImportError, gym.error.DependencyNotInstalled) as exc:
        cause = exc if isinstance(exc, ImportError) else exc.__cause__ or exc.__context__
        package = getattr(cause, "name", None)
        what = f"the package {package!r} is missing" if package else "a package is missing"
        advice = str(exc).splitlines()[0] if str(exc) else f"pip install {package}"
        raise UsageError(f"--env {name}: {what} ({advice})") from None


def config_argv(argv: list[str]) -> list[str]:
    """``--config FILE``: the flags of a run's config.json (its "args") in place of ``--config FILE``,
    ahead of the flags given beside it, which therefore override them (argparse keeps the last).
    ``resume`` and ``fresh`` are left out: they belong to the run folder, not to the run.  Bad input
    exits with status 2 and one line, before anything is written."""
    import dataclasses
    import json
    from pathlib import Path
    where = [i for i, a in enumerate(argv) if a == "--config" or a.startswith("--config=")]
    if not where:
        return argv
    if len(where) > 1:
        usage_exit("--config: given more than once; give one run's config.json")
    i = where[0]
    if argv[i] == "--config" and i + 1 >= len(argv):
        usage_exit("--config: expected a file, e.g. --config runs/CartPole-v1/ppo/seed0/config.json")
    path = Path(argv[i].split("=", 1)[1] if "=" in argv[i] else argv[i + 1])
    rest = argv[:i] + argv[i + (1 if "=" in argv[i] else 2):]
    try:
        saved = json.loads(path.read_text()).get("args")
        if not isinstance(saved, dict) or not isinstance(saved.get("algo"), str):
            raise ValueError
    except (OSError, ValueError, AttributeError):
        usage_exit(f"--config: {path} is not a run's config.json (a JSON object whose \"args\" name the run's "
                   "flags); give <out>/<task>/<algo>/seed<k>/config.json")
    from runkeeper.cli import ALIASES
    fields = {f.name: f for f in dataclasses.fields(load_algorithm(saved["algo"]).Args)}
    flags = []
    for key, value in saved.items():
        key = ALIASES.get(key, key)
        if key not in fields:
            usage_exit(f"--config: {path} has the argument {key!r}, which --algo {saved['algo']} does not "
                       "take (written by another version of the code); pass the flags yourself")
        if key in ("resume", "fresh") or not fields[key].metadata.get("cli", True) or value is None:
            continue
        flag = "--" + key.replace("_", "-")
        flags.append((flag if value else "--no-" + flag[2:]) if isinstance(value, bool) else f"{flag}={value}")
    return flags + rest


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    argv = config_argv(argv)              # --config FILE: a run's flags, overridden by those beside it
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", default="")
    pre.add_argument("--env", default="")
    pre.add_argument("--threads", type=int, default=1)
    known, _ = pre.parse_known_args(argv)

    from runkeeper.cli import CommonArgs, UsageError, add_dataclass_args, check_threads, from_namespace, resolve
    try:
        check_threads(known.threads)   # before torch starts any: more threads than cores only contend
    except UsageError as exc:
        usage_exit(str(exc))
    import torch
    torch.set_num_threads(known.threads)

    if any(a.startswith("--watch") for a in argv):
        return watch_main(argv)
    if any(a.startswith("--explain") for a in argv):
        return explain_main(argv)

    from hp_hr.speed import forced
    try:
        forced()                       # HPHR_KERNELS: refused now if unknown, before a grid starts its runs
    except ValueError as exc:
        usage_exit(str(exc))

    from protocol import grid
    if grid.is_grid_command(argv, known.algo, known.env):
        try:
            return grid.main(argv)
        except UsageError as exc:
            usage_exit(str(exc))
        except KeyboardInterrupt:      # Ctrl-C before or after the runs (during them the grid stops itself)
            print("run.py: interrupted; the same command continues the grid", file=sys.stderr)
            return 130

    if not known.algo:
        parser = argparse.ArgumentParser(
            prog="run.py", description="HP/HR reference implementation (see README.md).",
            formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_epilog(grid_flags=True))
        add_dataclass_args(parser, CommonArgs)
        if any(a in ("-h", "--help") for a in argv):
            parser.print_help()
            return 0
        usage_exit("--algo is required; choose one of " + ", ".join(ALGOS))

    module = load_algorithm(known.algo)
    parser = argparse.ArgumentParser(prog="run.py", formatter_class=argparse.RawDescriptionHelpFormatter,
                                     description=(module.__doc__ or "").strip().splitlines()[0],
                                     epilog=_epilog())
    add_dataclass_args(parser, module.Args)
    ns = parser.parse_args(argv)
    args = from_namespace(module.Args, ns)
    if not args.env:
        usage_exit("--env is required; see --help for the tasks")
    from predicates.registry import TaskError, get_task
    from runkeeper.cli import planned_steps, preflight
    try:
        task = resolve_task(args, load_task(args.env, get_task))
        args = resolve(args, task)
        if hasattr(module, "validate"):
            module.validate(args, task)
        preflight(args, task)          # the env's spaces and psi on the first observation, before any file
    except (TaskError, UsageError) as exc:
        usage_exit(str(exc))
    from runkeeper.cli import prior_label
    print(f"prior: {prior_label(args)}", flush=True)
    steps, unit = planned_steps(args)
    if steps != args.total_steps:      # said at the start: the budget is used in whole units
        print(f"note: --total-steps {args.total_steps} runs as {steps} agent steps ({unit})", file=sys.stderr)
    try:
        summary = module.train(args, task)
    except UsageError as exc:          # refused at start (the run folder, the checkpoint, --out)
        usage_exit(str(exc))
    except OSError as exc:             # a full disk outside the loop's guard (closing the last logs)
        print(f"run.py: error: {exc.strerror or exc} ({type(exc).__name__} errno {exc.errno}); the run "
              "stopped", file=sys.stderr)
        return 1
    if summary.get("status") != "finished":
        return 1                       # the Keeper has said why, in one line
    score = summary["final_score"]
    score = f"{score:.2f}" if isinstance(score, float) else str(score)
    print(f"{args.algo} on {task.name}, seed {args.seed}: final score {score} "
          f"after {summary['budget_used']} steps ({summary['wall_s']:.1f} s); run folder: {summary.get('run_dir', '')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
