"""Arguments shared by every algorithm, and the small bridge from typed dataclasses to argparse.

Each algorithm file declares ``@dataclass class Args(CommonArgs)`` with its own hyperparameters,
each field carrying a one-line help (``field(default=..., metadata={"help": ...})``, the CleanRL
convention).  ``run.py`` turns that dataclass into command-line flags.
"""
from __future__ import annotations

import argparse
import dataclasses
import typing
from dataclasses import dataclass, field

from hp_hr.potential import check_simplex
from hp_hr.prior import prior_weights
from hp_hr.variants import VARIANTS


class UsageError(ValueError):
    """Bad input: ``run.py`` prints the message as one line and exits with status 2."""


def arg(default, help: str, **kw):
    """A dataclass field with a one-line help text."""
    return field(default=default, metadata={"help": help, **kw})


# The HP/HR strength each algorithm name implies (docs/design.md §1): H-variants switch both hooks on,
# PBRS-PPO only the shaping, base algorithms and RND-PPO neither (the registry: hp_hr/variants.py).
HOOK_DEFAULTS = {name: (v.beta0, v.lam) for name, v in VARIANTS.items()}


@dataclass
class CommonArgs:
    algo: str = arg("", "algorithm (see --help for the list)")
    env: str = arg("", "task: a paper task name, a small test task, or any gymnasium id")
    seed: int = arg(0, "random seed (the paper's ten: 0,7,13,21,42,63,84,123,207,999)")
    total_steps: typing.Optional[int] = arg(None, "training budget in agent steps (default: the paper's budget for the task)")
    beta0: typing.Optional[float] = arg(None, "HP strength beta_0, annealed to 0 over the last 35%% (default 0.6 for H-variants, 0 otherwise)")
    lam: typing.Optional[float] = arg(None, "HR strength lambda (default 0.5 for H-variants and pbrs-ppo, 0 otherwise)")
    weights: str = arg("0.25,0.25,0.25,0.25", "prior weights w for sama,dana,bheda,danda (on the simplex)")
    drop: str = arg("", "drop these prior components (comma-separated), renormalising the rest (Sec. IV-G)")
    alpha: str = arg("", "predicate weights alpha (comma-separated, on the simplex; default uniform 1/J)")
    predicates: str = arg("", "your own predicate set instead of the task's: FILE.py:CLASS or MODULE:CLASS (Sec. VIII-B)")
    corrupt: float = arg(0.0, "stress test (Sec. VIII-A): invert a seeded fraction of the predicates, e.g. 0.25 (protocol/corrupt.py)")
    eta: float = arg(1.0, "sama: weight of the safety-violation indicator (paper gives no value)")
    kappa: float = arg(0.5, "danda: weight of the TD-error variance (paper gives no value)")
    beta_anneal: float = arg(0.35, "fraction of the budget over which beta is annealed to 0 (Sec. III-C)")
    eval_every: typing.Optional[int] = arg(None, "evaluate every N agent steps (default: the task's, Sec. V-C)")
    eval_episodes: typing.Optional[int] = arg(None, "deterministic episodes per evaluation (default: the task's)")
    early_stop: bool = arg(False, "stop when the smoothed eval return has not improved for --patience-frac of the budget (Sec. V-C)")
    patience_frac: float = arg(0.1, "early-stopping patience as a fraction of the budget")
    early_stop_after: float = arg(0.5, "early stopping is checked only after this fraction of the budget")
    out: str = arg("runs", "root folder of run folders: <out>/<task>/<algo>/seed<k>/")
    tag: str = arg("", "suffix of the algorithm folder (<algo>+<tag>), for ablations")
    device: str = arg("cpu", "torch device: cpu or cuda")
    threads: int = arg(1, "torch CPU threads (one is the steady choice on small machines)")
    quiet: bool = arg(False, "hide the progress bar")
    checkpoint_every: int = arg(100_000, "write checkpoint.pt every N agent steps (and on SIGTERM/SIGINT); 0: never")
    resume: bool = arg(False, "insist on continuing from the run folder's checkpoint (the default when one exists)")
    fresh: bool = arg(False, "ignore any checkpoint in the run folder and start over")
    audit: bool = arg(True, "record the bounded audit trail audit.jsonl (Sec. III-D); --no-audit turns it off")
    audit_records: int = arg(2000, "at most this many decision (and reward) records in audit.jsonl")
    track: str = arg("", "also log to TensorBoard event files in the run folder (tensorboard), or to Weights & Biases synced from them (wandb: pip install wandb)")
    capture_video: bool = arg(False, "record the first episode of each evaluation as mp4 in the run folder's videos/ (tasks that render; needs moviepy)")

    # filled in by ``resolve``
    weights_v: tuple = arg((), "resolved prior weights", cli=False)
    alpha_v: typing.Optional[tuple] = arg(None, "resolved predicate weights", cli=False)


def _parse_floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{name}: expected comma-separated numbers, got {text!r}") from None


def resolve(args: CommonArgs, task) -> CommonArgs:
    """Fill task-dependent defaults and validate; raise ``UsageError`` with one clear line.

    Call ``run.resolve_task`` first when the user may have given ``--predicates`` or ``--corrupt``.
    """
    if args.algo not in task.algos:
        kind = task.action
        acts = VARIANTS[args.algo].actions if args.algo in VARIANTS else ()
        need = acts[0] if len(acts) == 1 else None
        if need and need != kind:
            raise UsageError(f"--algo {args.algo}: needs {need} actions, but {task.name} has {kind} actions;"
                             f" choose one of {', '.join(task.algos)}")
        raise UsageError(f"--algo {args.algo}: not available on {task.name}; choose one of {', '.join(task.algos)}")
    beta_d, lam_d = HOOK_DEFAULTS[args.algo]
    if args.beta0 is None:
        args.beta0 = beta_d
    if args.lam is None:
        args.lam = lam_d
    if args.beta0 < 0:
        raise UsageError(f"--beta0: must be >= 0 (it scales a prior that is annealed to 0), got {args.beta0}")
    if args.beta0 > 0 and beta_d == 0.0:
        raise UsageError(f"--beta0: {args.algo} has no heuristic prior; use the H-variant "
                         f"(h-{args.algo.split('-')[-1]}) to set beta0 > 0")
    if args.lam != 0 and lam_d == 0.0:
        raise UsageError(f"--lam: {args.algo} has no reward shaping; use an H-variant or pbrs-ppo to set lambda")
    if args.total_steps is None:
        args.total_steps = task.budget
    if args.total_steps <= 0:
        raise UsageError(f"--total-steps: must be a positive number of agent steps, got {args.total_steps}")
    if args.eval_every is None:
        # the task's interval; a budget shorter than ten intervals (quick runs) evaluates ten times
        args.eval_every = task.eval_every if args.total_steps >= 10 * task.eval_every else max(1, args.total_steps // 10)
    if args.eval_every <= 0:
        raise UsageError(f"--eval-every: must be positive, got {args.eval_every}")
    if args.eval_episodes is None:
        args.eval_episodes = task.eval_episodes
    if args.eval_episodes <= 0:
        raise UsageError(f"--eval-episodes: must be positive, got {args.eval_episodes}")
    if not 0 < args.patience_frac <= 1 or not 0 <= args.early_stop_after <= 1:
        raise UsageError(f"--patience-frac/--early-stop-after: expected fractions in (0, 1] and [0, 1], got "
                         f"{args.patience_frac} and {args.early_stop_after}")
    if not 0 <= args.beta_anneal <= 1:
        raise UsageError(f"--beta-anneal: expected a fraction in [0, 1], got {args.beta_anneal}")
    if args.checkpoint_every < 0:
        raise UsageError(f"--checkpoint-every: must be >= 0 (0 turns checkpoints off), got {args.checkpoint_every}")
    if args.resume and args.fresh:
        raise UsageError("--resume and --fresh: choose one (continue the checkpoint, or start over)")
    if args.audit_records < 1:
        raise UsageError(f"--audit-records: must be >= 1, got {args.audit_records}")
    if args.threads < 1:
        raise UsageError(f"--threads: must be >= 1, got {args.threads}")
    try:
        drop = [d.strip() for d in args.drop.split(",") if d.strip()]
        args.weights_v = tuple(prior_weights(_parse_floats(args.weights, "--weights"), drop or None).tolist())
        if args.alpha:
            n = len(task.predicate_names)
            if n == 0:
                raise UsageError(f"--alpha: {task.name} has no predicates to weight")
            args.alpha_v = tuple(check_simplex(_parse_floats(args.alpha, "--alpha"), n, "--alpha").tolist())
    except UsageError:
        raise
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.device.startswith("cuda"):
        import torch
        if not torch.cuda.is_available():
            raise UsageError("--device cuda: no CUDA device is visible to torch; use --device cpu")
    elif args.device != "cpu":
        raise UsageError(f"--device: expected cpu or cuda, got {args.device!r}")
    return args


def add_dataclass_args(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    """One ``--flag`` per dataclass field (underscores become dashes), typed and with its help."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.metadata.get("cli", True):
            continue
        flag = "--" + f.name.replace("_", "-")
        typ = hints[f.name]
        if typing.get_origin(typ) is typing.Union:
            typ = next(t for t in typing.get_args(typ) if t is not type(None))
        help_ = f.metadata.get("help", "")
        if typ is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_)
        else:
            parser.add_argument(flag, type=typ, default=f.default, help=help_ + " (default: %(default)s)",
                                metavar=typ.__name__.upper())


def from_namespace(cls, ns: argparse.Namespace):
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(ns).items() if k in names})

