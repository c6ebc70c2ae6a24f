"""Arguments shared by every algorithm, and the small bridge from typed dataclasses to argparse.

Each algorithm file declares ``@dataclass class Args(CommonArgs)`` with its own hyperparameters,
each field carrying a one-line help (``field(default=..., metadata={"help": ...})``, the CleanRL
convention).  ``run.py`` turns that dataclass into command-line flags.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

from hp_hr import speed
from hp_hr.memory import UNSEEN
from hp_hr.potential import check_simplex
from hp_hr.prior import prior_weights
from hp_hr.variants import VARIANTS


class UsageError(ValueError):
    """Bad input: ``run.py`` prints the message as one line and exits with status 2."""


def arg(default, help: str, **kw):
    """A dataclass field with a one-line help text."""
    return field(default=default, metadata={"help": help, **kw})


#: an old argument name grid.py still reads as the new one: SAC still accepts --lr for --learning-rate
#: (algorithms/sac.py), and protocol/grid.py's flag_values must count a job's --lr as learning_rate
ALIASES = {"lr": "learning_rate"}

#: the range of every float argument (any algorithm's), checked after the defaults are filled in:
#: name -> (low, high, low included, high included); every float argument must also be finite.
#: The upper bounds are what the formulas carry in float32 with room to spare, each far above any
#: value a run could want; the reason for each:
RANGES = {
    # HR adds lam * (gamma Phi(s') - Phi(s)) with Phi in [0, 1], so |shaping| <= lam per step; at 100
    # (200x the paper's 0.5) returns and squared value errors stay far inside float32
    "lam": (0.0, 100.0, True, True),
    # beta_t * HP with |HP| <= 1 is added to float32 logits that go through exp (softmax): 50 (80x the
    # paper's 0.6) keeps e^50 ~ 5e21 far below float32's limit (e^88)
    "beta0": (0.0, 50.0, True, True),
    # sama's and danda's weights on raw sub-scores that are z-scored before use; 1e6 keeps their
    # running second moments (squares, float64) finite for any raw score a task gives
    "eta": (0.0, 1e6, True, True), "kappa": (0.0, 1e6, True, True),
    "gamma": (0.0, 1.0, True, True), "int_gamma": (0.0, 1.0, True, True), "gae_lambda": (0.0, 1.0, True, True),
    # Adam and RMSprop move each weight by about lr per update: at 1 an initialised weight (|w| < 1)
    # moves by its own size each update; larger only overflows the weights (1e300 does at once)
    "learning_rate": (0.0, 1.0, False, True),
    # the floor of Adam's denominator sqrt(v) + eps: at 1 Adam is already plain SGD at rate lr
    "adam_eps": (0.0, 1.0, False, True),
    # PPO's ratio clip [1 - c, 1 + c]: above 1 the lower side is gone, at 10 ratios of 11 pass
    "clip_coef": (0.0, 10.0, False, True),
    # a gradient-norm threshold: 1e6 is far above any norm of a run that works, i.e. no clipping
    "max_grad_norm": (0.0, 1e6, False, True),
    # weights of loss terms: 1e3 (2000x the defaults) keeps the weighted float32 loss finite
    "ent_coef": (0.0, 1e3, True, True), "vf_coef": (0.0, 1e3, True, True), "int_coef": (0.0, 1e3, True, True),
    # L2 decay adds wd * w to each gradient: at 1 it is as large as the weight itself
    "weight_decay": (0.0, 1.0, True, True), "adam_beta1": (0.0, 1.0, True, False),
    "adam_beta2": (0.0, 1.0, True, False),
    "int_anneal": (0.0, 1.0, True, True),
    # the clip of RND's input z-scores: 1e3 standard deviations is no clip at all
    "obs_clip": (0.0, 1e3, False, True),
    # SAC's temperature: alpha * log pi enters the float32 critic targets; 1e3 is 1000x the default
    "alpha_init": (0.0, 1e3, False, True), "tau": (0.0, 1.0, False, True),
    # DQN's Boltzmann temperature: Q / tau is a logit; below 1e-3 the draw is greedy already and Q / tau
    # only nears overflow, above 1e3 it is uniform already
    "tau_start": (1e-3, 1e3, True, True), "tau_end": (1e-3, 1e3, True, True),
}
#: the budget's ceiling: 1000x the largest paper budget (1e7 steps); at this code's few thousand steps
#: per second it is years of one core
MAX_TOTAL_STEPS = 10 ** 10
#: the most sub-envs of a vector env: they step one after another in this process (SyncVectorEnv),
#: so more add no speed, only memory (each holds its own emulator); 16x the largest default (16)
MAX_NUM_ENVS = 256
#: bounds of other whole-number arguments (any algorithm's): name -> (low, high, the reason for high)
INT_RANGES = {
    "rnd_embed": (1, 4096, "the RND networks' output width; 32x the paper's 128"),
    "hp_candidates": (1, 1024, "candidate actions scored per decision; 64x the default"),
    "num_candidates": (1, 1024, "candidate actions scored per decision; 64x the default"),
    "update_epochs": (1, 1000, "passes over each rollout; 250x the default"),
    "updates_per_step": (1, 1000, "gradient updates per env step; 1000x the default"),
    "audit_records": (1, 10 ** 6, "a record is about 0.3 kB: 1e6 is about 300 MB of audit.jsonl"),
}


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), or the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def check_threads(threads: int) -> None:
    """``--threads`` between 1 and the usable cores: torch starts about two threads per one asked
    for, and more threads than cores only contend (10000 took a 2-core machine down)."""
    cores = usable_cores()
    if not 1 <= threads <= cores:
        raise UsageError(f"--threads: must be between 1 and the {cores} usable cores of this machine, got {threads}")


def bound_text(name: str) -> str:
    """The allowed values of an argument, for --help ('' where it has no stated bound)."""
    if name in RANGES:
        return _interval(*RANGES[name])
    if name in INT_RANGES:
        return f"in [{INT_RANGES[name][0]}, {INT_RANGES[name][1]}]"
    return {"total_steps": f"in [1, {MAX_TOTAL_STEPS:.0e}]", "num_envs": f"in [1, {MAX_NUM_ENVS}]",
            "threads": "in [1, the usable cores]"}.get(name, "")
#: the most evaluation episodes a run may ask for: each is an env of its own, built at once
MAX_EVAL_EPISODES = 1000
#: seeds are numpy seeds (< 2**32), and evaluation uses seed + 10000 + k
MAX_SEED = 2 ** 31 - 1
TAG = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+=-]*")
DEVICE = re.compile(r"(cpu|cuda)(:\d+)?")


def _interval(low: float, high: float, low_in: bool, high_in: bool) -> str:
    if high == math.inf:
        return f"{'>=' if low_in else '>'} {low:g}"
    return f"in {'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"


def check_values(args) -> None:
    """Every float argument finite and inside its documented range (``RANGES``); one line naming the
    flag otherwise.  A NaN slips through a plain comparison (``nan < 0`` is False), hence the test."""
    for f in dataclasses.fields(args):
        value = getattr(args, f.name)
        if isinstance(value, int) and not isinstance(value, bool) and f.name in INT_RANGES:
            low, high, why = INT_RANGES[f.name]
            if not low <= value <= high:
                raise UsageError(f"--{f.name.replace('_', '-')}: must be in [{low}, {high}] ({why}), got {value}")
        if not isinstance(value, float) or not f.metadata.get("cli", True):
            continue
        flag = "--" + f.name.replace("_", "-")
        if not math.isfinite(value):
            raise UsageError(f"{flag}: must be a finite number, got {value}")
        if f.name in RANGES:
            low, high, low_in, high_in = RANGES[f.name]
            fraction = high <= 1.0 and f.name not in ("learning_rate", "adam_eps", "weight_decay")
            if not (low <= value if low_in else low < value):
                side = _interval(*RANGES[f.name]) if fraction else f"{'>=' if low_in else '>'} {low:g}"
                raise UsageError(f"{flag}: must be {side}, got {value:g}")
            if not (value <= high if high_in else value < high):
                side = _interval(*RANGES[f.name]) if fraction else \
                    f"{'<=' if high_in else '<'} {high:g} (the most its formulas carry; see --help)"
                raise UsageError(f"{flag}: must be {side}, got {value:g}")


def same_setting(name: str, saved, now) -> bool:
    """Whether a checkpoint's setting and this run's are the same; ``--predicates`` files are
    compared as resolved paths (``./p.py:C`` and ``p.py:C`` are one file)."""
    if name == "predicates" and isinstance(saved, str) and isinstance(now, str) and saved and now:
        return _predicates_key(saved) == _predicates_key(now)
    return saved == now


def _predicates_key(spec: str) -> str:
    where, sep, cls = spec.rpartition(":")
    return f"{Path(where).resolve()}:{cls}" if sep and where.endswith(".py") else spec


# The HP/HR strength each algorithm name implies (docs/design.md §1): H-variants switch both hooks on,
# PBRS-PPO only the shaping, base algorithms and RND-PPO neither (the registry: hp_hr/variants.py).
HOOK_DEFAULTS = {name: (v.beta0, v.lam) for name, v in VARIANTS.items()}


@dataclass
class CommonArgs:
    algo: str = arg("", "algorithm (see --help for the list)")
    env: str = arg("", "task: a paper task name, a small test task, or any gymnasium id")
    seed: int = arg(0, "random seed (the paper's ten, Sec. V-C, are runkeeper.seeding.PAPER_SEEDS)")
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
    device: str = arg("cpu", "torch device: cpu, cpu:0, cuda or cuda:N")
    threads: int = arg(1, "torch CPU threads (one is the steady choice on small machines)")
    quiet: bool = arg(False, "hide the progress bar")
    checkpoint_every: int = arg(100_000, "write checkpoint.pt every N agent steps (and on SIGTERM/SIGINT); 0: never")
    resume: bool = arg(False, "insist on continuing from the run folder's checkpoint (the default when one exists)")
    fresh: bool = arg(False, "ignore any checkpoint in the run folder and start over")
    audit: bool = arg(True, "record the bounded audit trail audit.jsonl (Sec. III-D); --no-audit turns it off")
    audit_records: int = arg(2000, "at most this many decision (and reward) records in audit.jsonl")
    track: str = arg("", "also log to TensorBoard event files in the run folder (tensorboard), or to Weights & Biases synced from them (wandb: pip install wandb)")
    capture_video: bool = arg(False, "record the first episode of each evaluation as mp4 in the run folder's videos/ (tasks that render; needs moviepy)")
    fast_prior: bool = arg(False, "compute the prior on its compiled path (hp_hr/speed/, numba): the numpy reference's numbers, faster; grids and benchmarks pass it")
    unseen: str = arg("zero", "how the prior's memory reads a (s, a) slot it has seen little of: zero (statistics 0 where unvisited) or shrink (each statistic pulled towards its mean over all transitions, hp_hr/memory.py)")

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
    check_values(args)
    if not 0 <= args.seed <= MAX_SEED:
        raise UsageError(f"--seed: must be between 0 and {MAX_SEED}, got {args.seed}")
    if args.tag and (not TAG.fullmatch(args.tag) or ".." in args.tag):
        raise UsageError(f"--tag: {args.tag!r} is not a plain name (letters, digits and _ . + = -, no '..', "
                         "no path separator); it names the folder <algo>+<tag>")
    if args.beta0 < 0:
        raise UsageError(f"--beta0: must be >= 0 (it scales a prior that is annealed to 0), got {args.beta0}")
    if args.beta0 > 0 and beta_d == 0.0:
        raise UsageError(f"--beta0: {args.algo} has no heuristic prior; use the H-variant "
                         f"(h-{args.algo.split('-')[-1]}) to set beta0 > 0")
    if args.lam != 0 and lam_d == 0.0:
        raise UsageError(f"--lam: {args.algo} has no reward shaping; use an H-variant or pbrs-ppo to set lambda")
    if args.total_steps is None:
        args.total_steps = task.budget
    if not 0 < args.total_steps <= MAX_TOTAL_STEPS:
        raise UsageError(f"--total-steps: must be a positive number of agent steps up to {MAX_TOTAL_STEPS:.0e}, "
                         f"got {args.total_steps}")
    num_envs = getattr(args, "num_envs", 1)
    if not 1 <= num_envs <= MAX_NUM_ENVS:
        raise UsageError(f"--num-envs: must be between 1 and {MAX_NUM_ENVS} (the envs step one after another "
                         f"in this process), got {num_envs}")
    if args.eval_every is None:
        # the task's interval; a budget shorter than ten intervals (quick runs) evaluates ten times
        args.eval_every = task.eval_every if args.total_steps >= 10 * task.eval_every else max(1, args.total_steps // 10)
    if args.eval_every <= 0:
        raise UsageError(f"--eval-every: must be positive, got {args.eval_every}")
    if args.eval_episodes is None:
        args.eval_episodes = task.eval_episodes
    if not 0 < args.eval_episodes <= MAX_EVAL_EPISODES:
        raise UsageError(f"--eval-episodes: must be between 1 and {MAX_EVAL_EPISODES} (one env is built per "
                         f"episode), got {args.eval_episodes}")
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
    check_threads(args.threads)
    if args.unseen not in UNSEEN:
        raise UsageError(f"--unseen: expected one of {', '.join(UNSEEN)}, got {args.unseen!r}")
    resolve_prior_path(args)
    try:
        drop = [d.strip() for d in args.drop.split(",") if d.strip()]
        twice = sorted({d for d in drop if drop.count(d) > 1})
        if twice:
            raise UsageError(f"--drop: {', '.join(twice)} named twice; name each component once")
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
    if not DEVICE.fullmatch(args.device):
        raise UsageError(f"--device: expected cpu, cpu:0, cuda or cuda:N, got {args.device!r}")
    if args.device.startswith("cpu:") and args.device != "cpu:0":
        raise UsageError(f"--device {args.device}: torch has one CPU device, cpu:0 (--threads sets the cores)")
    if args.device.startswith("cuda"):
        import torch
        if not torch.cuda.is_available():
            raise UsageError(f"--device {args.device}: no CUDA device is visible to torch; use --device cpu")
        index = int(args.device.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise UsageError(f"--device {args.device}: torch sees {torch.cuda.device_count()} CUDA device(s), "
                             f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")
    return args


def resolve_prior_path(args) -> None:
    """Set ``args.fast_prior`` to the path the prior will run: ``--fast-prior``, unless ``HPHR_KERNELS``
    forces one (``hp_hr/speed/__init__.py``).  ``--fast-prior`` without numba warns and runs the
    numpy reference (the same numbers, so a grid still runs where numba is missing); a forced
    ``HPHR_KERNELS=numba`` without numba, or an unknown value, is a ``UsageError``."""
    try:
        force = speed.forced()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if force is not None:
        args.fast_prior = force
    if args.fast_prior and args.beta0 > 0 and not speed.available():
        if force:
            raise UsageError(f"{speed.ENV}=numba: numba is not installed; pip install -r requirements.txt, or unset "
                             f"{speed.ENV} to run the numpy reference")
        print("warning: --fast-prior: numba is not installed, so the prior runs its numpy reference (the same "
              "numbers, slower); pip install -r requirements.txt for the compiled path", file=sys.stderr)
        args.fast_prior = False
    if args.fast_prior and args.beta0 > 0 and getattr(args, "unseen", "zero") != "zero":
        print(f"note: --unseen {args.unseen}: the compiled path reads unseen slots as zero only, so the prior "
              "runs its numpy reference (--fast-prior is ignored)", file=sys.stderr)
        args.fast_prior = False


def prior_label(args) -> str:
    """Which path computes the prior of a run (its first printed line, config.json's ``prior``)."""
    if not (getattr(args, "beta0", 0) or 0) > 0:
        return "off (beta0 = 0)"
    return speed.label(bool(getattr(args, "fast_prior", False)))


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
        if bound_text(f.name):
            help_ += f"; {bound_text(f.name)}"
        names = (flag, *f.metadata.get("aliases", ()))           # e.g. SAC's old --lr
        if typ is bool:
            parser.add_argument(*names, dest=f.name, action=argparse.BooleanOptionalAction, default=f.default,
                                help=help_)
        else:
            parser.add_argument(*names, dest=f.name, type=typ, default=f.default,
                                help=help_ + " (default: %(default)s)", metavar=typ.__name__.upper())


def from_namespace(cls, ns: argparse.Namespace):
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(ns).items() if k in names})



def preflight(args: CommonArgs, task) -> None:
    """What can be checked of the env before any file is written (run.py calls it before training):
    one training env, built as the run builds its own and reset with the run's seed, so that the
    predicate wrapper checks psi on the first observation (Sec. III-B: J values in [0, 1]); then its
    spaces against what the learners take (arrays in, discrete or box actions out).  ``UsageError``
    with one line otherwise.  It draws nothing from the global generators the run seeds afterwards."""
    import gymnasium as gym
    from gymnasium import spaces

    from hp_hr.potential import PredicateError
    try:
        env = task.make_env(train=True, alpha=args.alpha_v)
    except (ImportError, gym.error.DependencyNotInstalled) as exc:
        name = getattr(exc, "name", None) or str(exc).split("\n")[0]
        raise UsageError(f"--env {task.name}: the optional dependency {name!r} is missing; "
                         "pip install -r requirements.txt") from None
    try:
        obs, act = env.observation_space, env.action_space
        if not isinstance(obs, spaces.Box):
            raise UsageError(f"--env {task.name}: its observations are {type(obs).__name__} ({obs}), not an array "
                             "(a gymnasium Box), and the networks of Sec. IV-D take arrays; wrap the env (e.g. "
                             "gymnasium's FlattenObservation) or choose another task")
        if not isinstance(act, (spaces.Discrete, spaces.Box)):
            raise UsageError(f"--env {task.name}: its actions are {type(act).__name__} ({act}); the learners act "
                             "in Discrete or Box action spaces only")
        if task.network == "cnn" and (len(obs.shape) != 3 or min(obs.shape[:2]) < 36):
            raise UsageError(f"--env {task.name}: the CNN of Sec. IV-D needs images of at least 36x36 pixels "
                             f"(height, width, channels), got shape {obs.shape}")
        if hasattr(args, "buffer_size"):
            check_replay_memory(args, obs, act)
        try:
            env.reset(seed=args.seed)
        except PredicateError as exc:
            raise UsageError(f"{exc} (first observation, seed {args.seed})") from None
    finally:
        env.close()


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation: MemAvailable of /proc/meminfo, else the free
    physical pages (sysconf), else None (unknown: nothing is refused)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def check_replay_memory(args, obs_space, action_space) -> None:
    """Refuse a replay memory that cannot fit: its bytes (``runkeeper.replay.replay_bytes``, the rows
    the budget can fill) against the memory available now, before the run allocates it."""
    from runkeeper.replay import replay_bytes
    need = replay_bytes(args.buffer_size, getattr(args, "num_envs", 1), obs_space, action_space, args.total_steps)
    free = available_memory()
    if free is not None and need > free:
        raise UsageError(f"--buffer-size {args.buffer_size}: the replay memory needs about {need / 2**20:,.0f} MiB "
                         f"and {free / 2**20:,.0f} MiB are available (MemAvailable); lower --buffer-size or "
                         "--total-steps, or free memory")


def planned_steps(args) -> tuple[int, str]:
    """The agent steps a run will take for its ``--total-steps`` and the unit it takes them in: PPO
    and RND-PPO use the budget in whole updates of ``steps_per_update``, A2C in whole rollouts of
    ``num_envs x num_steps`` (both round down), DQN and SAC in vector steps of ``num_envs`` (up)."""
    total = int(args.total_steps)
    if hasattr(args, "steps_per_update"):
        unit, what = int(args.steps_per_update), f"whole updates of --steps-per-update {args.steps_per_update}"
        return total // unit * unit, what
    if hasattr(args, "num_steps"):
        unit = int(args.num_envs) * int(args.num_steps)
        return total // unit * unit, f"whole rollouts of {args.num_envs} envs x {args.num_steps} steps"
    unit = int(getattr(args, "num_envs", 1))
    return -(-total // unit) * unit, f"vector steps of {unit} envs"
