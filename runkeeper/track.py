"""What users of CleanRL or Stable-Baselines3 expect beside the CSV files: TensorBoard (and Weights &
Biases) scalars, evaluation videos, and the rendered frames the explain view shows.

``--track tensorboard`` writes TensorBoard event files into the run folder (``tensorboard --logdir
runs`` shows every run by its path), with the same numbers as train.csv and evals.csv under
CleanRL's tag names where CleanRL has one, plus what the method adds (``TAGS`` below):

    charts/episodic_return, charts/episodic_length   each finished training episode (native score)
    charts/SPS                                       at each metrics row
    losses/..., charts/learning_rate                 the algorithm's metrics (train.csv's columns)
    eval/episodic_return, eval/return_std, eval/steps, eval/seconds   each evaluation (evals.csv)
    hp/beta_t                                        the prior's strength
    hp/<sub-score>        mean named contribution beta_t w_k h_hat_k(s, a) of sama, dana, bheda, danda
                          to log pi'(a|s) - log pi(a|s), over sub-env 0's decisions since the last row
    hp/log_z, hp/log_odds the same decisions' log Z_s and log-odds change (Sec. III-D)
    hp/margin_<sub-score> DQN's greedy decisions: the component's share of the margin over the runner-up
    hr/<predicate>        mean increment lambda alpha_j (gamma psi_j(s') - psi_j(s)) of sub-env 0's rewards
    hr/share_<predicate>  its share of the shaping's magnitude, sum |increment_j| / sum_j' |increment_j'|
    hr/shaping            the mean r' - r of the same rewards

The hp/ and hr/ means are running sums over every decision and shaped reward of sub-env 0 since the
previous metrics row, not over the audit trail's bounded sample (at a 3M-step budget and 2000 records
that would be one or two decisions a point): under ``--track`` the audit trail hands each of them to
``Tracker.audit_record`` (``runkeeper.audit.AuditLog.tally``), one float64 decomposition per step,
which draws no random number and changes no other log.  Without the audit (``--no-audit``, or an
algorithm without prior and shaping) those tags are absent.

``--track wandb`` (an optional extra: ``pip install wandb``) starts a Weights & Biases run synced from
the same event files (``sync_tensorboard``, as CleanRL does); ``WANDB_PROJECT`` (default ``hp-hr``),
``WANDB_ENTITY`` and ``WANDB_MODE=offline`` are read by wandb itself.
"""
from __future__ import annotations

import dataclasses
import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np

#: train.csv metric -> TensorBoard tag (CleanRL's where it has the quantity; others under train/)
TAGS = {"policy_loss": "losses/policy_loss", "value_loss": "losses/value_loss", "entropy": "losses/entropy",
        "approx_kl": "losses/approx_kl", "clip_frac": "losses/clipfrac", "explained_variance": "losses/explained_variance",
        "learning_rate": "charts/learning_rate", "td_loss": "losses/td_loss", "q_mean": "losses/q_values",
        "qf_loss": "losses/qf_loss", "actor_loss": "losses/actor_loss", "alpha": "losses/alpha",
        "value_loss_int": "losses/value_loss_int", "rnd_loss": "losses/rnd_loss", "epsilon": "charts/epsilon",
        "beta": "hp/beta_t", "beta_t": "hp/beta_t", "kl_biased_vs_base": "hp/kl_biased_vs_base",
        "kl_prior": "hp/kl_prior", "sir_kl": "hp/sir_kl", "audit_err": "hp/audit_err"}
BACKENDS = ("tensorboard", "wandb")


def _usage(message: str):
    from runkeeper.cli import UsageError
    return UsageError(message)


def tracker_for(args) -> tuple[str, ...]:
    """The backends ``--track`` names (comma-separated; wandb implies the TensorBoard files it syncs);
    ``UsageError`` for an unknown one or a missing package."""
    names = tuple(dict.fromkeys(x.strip() for x in str(getattr(args, "track", "") or "").split(",") if x.strip()))
    for name in names:
        if name not in BACKENDS:
            raise _usage(f"--track: unknown backend {name!r}; choose tensorboard or wandb (comma-separated)")
    if names:
        try:
            import tensorboard  # noqa: F401  (torch's SummaryWriter needs it)
        except ImportError:
            raise _usage("--track: the 'tensorboard' package is missing; pip install -r requirements.txt") from None
    if "wandb" in names:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise _usage("--track wandb: the optional 'wandb' package is missing (not in requirements.txt); "
                         "pip install wandb, or use --track tensorboard") from None
    return names


class Tracker:
    """One run's TensorBoard writer (and wandb run); ``runkeeper.runlog.Run`` calls it with each row."""

    def __init__(self, run_dir: Path, args, task, backends: tuple[str, ...], resume: bool = False):
        self.dir = Path(run_dir)
        self.args, self.task, self.backends = args, task, backends
        self.purge_step: int | None = None     # set on resume: events after the checkpoint are dropped
        self.writer = None
        self._wandb = None
        self._closed = False
        self._reset_audit()
        if not resume:                         # a fresh run must not mix with an earlier run's events
            for old in self.dir.glob("events.out.tfevents.*"):
                old.unlink()

    def _writer(self):
        if self.writer is None:
            if "wandb" in self.backends:       # before the writer: wandb patches it to sync the events
                import wandb
                self._wandb = wandb.init(project=os.environ.get("WANDB_PROJECT", "hp-hr"), dir=str(self.dir),
                                         name=f"{self.task.name}/{self.args.algo}/seed{self.args.seed}",
                                         config=dataclasses.asdict(self.args), sync_tensorboard=True,
                                         resume="allow")
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(log_dir=str(self.dir), purge_step=self.purge_step)
            self.writer.add_text("config", "\n".join(f"{k}: {v}" for k, v in dataclasses.asdict(self.args).items()))
        return self.writer

    def scalar(self, tag: str, value, step: int) -> None:
        try:
            value = float(value)
        except (TypeError, ValueError):
            return
        if np.isfinite(value):
            self._writer().add_scalar(tag, value, step)

    # ---- what Run writes -------------------------------------------------------------------
    def episode(self, step: int, ret: float, length: int) -> None:
        self.scalar("charts/episodic_return", ret, step)
        self.scalar("charts/episodic_length", length, step)

    def metrics(self, step: int, sps: float, metrics: dict) -> None:
        self.scalar("charts/SPS", sps, step)
        for name, value in metrics.items():
            self.scalar(TAGS.get(name, f"train/{name}"), value, step)
        self._flush_audit(step)

    def evaluation(self, step: int, mean: float, std: float, eval_steps: int, eval_s: float) -> None:
        self.scalar("eval/episodic_return", mean, step)
        self.scalar("eval/return_std", std, step)
        self.scalar("eval/steps", eval_steps, step)
        self.scalar("eval/seconds", eval_s, step)
        self._writer().flush()

    # ---- the audit trail's records ---------------------------------------------------------
    def _reset_audit(self) -> None:
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._abs: dict[str, float] = {}

    def _add(self, tag: str, value: float) -> None:
        self._sums[tag] = self._sums.get(tag, 0.0) + float(value)
        self._counts[tag] = self._counts.get(tag, 0) + 1

    def audit_record(self, rec: dict) -> None:
        """Add one decision or reward record of sub-env 0 (runkeeper/audit.py) to the running sums whose
        means the next metrics row writes."""
        if rec.get("kind") == "decision":
            greedy = rec.get("branch") == "greedy"
            for k, v in rec["components"].items():
                self._add(f"hp/margin_{k}" if greedy else f"hp/{k}", v)
            if not greedy:
                self._add("hp/log_z", rec["log_z"])
                self._add("hp/log_odds", rec["log_odds"])
        elif rec.get("kind") == "reward":
            for j, v in rec["increments"].items():
                self._add(f"hr/{j}", v)
                self._abs[j] = self._abs.get(j, 0.0) + abs(float(v))
            self._add("hr/shaping", rec["shaped"] - rec["reward"])

    def _flush_audit(self, step: int) -> None:
        for tag, total in self._sums.items():
            self.scalar(tag, total / self._counts[tag], step)
        magnitude = sum(self._abs.values())
        if magnitude > 0:
            for j, v in self._abs.items():
                self.scalar(f"hr/share_{j}", v / magnitude, step)
        self._reset_audit()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.writer is not None:
            self.writer.close()
        if self._wandb is not None:
            self._wandb.finish()


# --------------------------------------------------------------------------------------------
# Rendering: evaluation videos and the explain view's frames
# --------------------------------------------------------------------------------------------

def enable_rgb_render(env) -> bool:
    """Ask ``env`` for ``rgb_array`` frames when its base env lists that mode; True when it does.

    The tasks build their envs without a render mode (rendering costs), so the mode is set on the base
    env afterwards: every env here reads ``render_mode`` only when ``render()`` is called, and none
    changes its dynamics or draws a random number for it."""
    base = env.unwrapped
    if "rgb_array" not in (base.metadata or {}).get("render_modes", ()):
        return False
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")     # pygame draws off screen, with no display to look for
    if base.render_mode is None:
        base.render_mode = "rgb_array"
    return base.render_mode == "rgb_array"


def check_capture(args, task) -> None:
    """``--capture-video`` needs moviepy and a task that renders rgb_array frames: ``UsageError`` if not."""
    if not getattr(args, "capture_video", False):
        return
    import warnings
    try:
        with warnings.catch_warnings():             # gym3's pinned imageio-ffmpeg imports pkg_resources, which warns
            warnings.simplefilter("ignore")
            import moviepy  # noqa: F401
            import moviepy.video.io.ImageSequenceClip  # noqa: F401  (what RecordVideo writes with)
    except ImportError:
        raise _usage("--capture-video: the 'moviepy' package is missing; pip install -r requirements.txt") from None
    except Exception as exc:  # noqa: BLE001 -- e.g. its ffmpeg helper failing to import
        raise _usage(f"--capture-video: moviepy does not import ({type(exc).__name__}: {exc}); "
                     "pip install -r requirements.txt in a fresh environment") from None
    env = task.make_env(train=False, with_predicates=False)
    try:
        ok = enable_rgb_render(env)
    finally:
        env.close()
    if not ok:
        raise _usage(f"--capture-video: {task.name} does not render rgb_array frames, so it has no video")


def video_env(env, folder: Path):
    """``env`` under gymnasium's ``RecordVideo``, recording only the episodes ``arm`` asks for."""
    import gymnasium as gym

    enable_rgb_render(env)

    class ArmedRecordVideo(gym.wrappers.RecordVideo):
        """Records the episode that starts at the reset after ``arm(name)``: the evaluation's first."""

        armed = False

        def arm(self, name: str) -> None:
            self.name_prefix, self.armed = name, True

        def _trigger(self, episode_id: int) -> bool:
            armed, self.armed = self.armed, False
            return armed

        def start_recording(self, video_name: str) -> None:
            super().start_recording(self.name_prefix)          # eval-step<N>.mp4, without an episode count

    wrapped = ArmedRecordVideo(env, str(folder), episode_trigger=lambda ep: wrapped._trigger(ep),
                               disable_logger=True)
    return wrapped


def png_bytes(frame: np.ndarray) -> bytes:
    """An RGB (or grey) uint8 image as PNG bytes: the format written out, without an imaging library."""
    img = np.ascontiguousarray(frame, dtype=np.uint8)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w, c = img.shape
    if c not in (1, 3, 4):
        img, c = img[:, :, :3], 3
    colour = {1: 0, 3: 2, 4: 6}[c]
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))    # filter type 0 on every row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


# --------------------------------------------------------------------------------------------
# Progress in a batch job's log
# --------------------------------------------------------------------------------------------

class PlainProgress:
    """The progress bar's stand-in where its stream is not a terminal (a batch job's log file, a
    pipe): one plain line each time the run passes another ``every`` (5%) of its budget, instead of
    tqdm's carriage-return-joined updates.  It offers the part of tqdm's interface ``Run`` uses: the
    line is printed at the ``set_postfix`` that follows the ``update`` passing a mark, so that it
    carries the steps/s just measured (``Run._progress``: about once a second)."""

    def __init__(self, total: int, desc: str, file, every: float = 0.05):
        self.total, self.desc, self.file, self.n = int(total), desc, file, 0
        self.stride = max(1, math.ceil(every * self.total))
        self.next_mark = min(self.stride, self.total)
        self.postfix: dict = {}
        self.pending = False

    def update(self, k: int) -> None:
        self.n += int(k)
        if self.n >= self.next_mark:                     # the last mark is the budget itself
            self.next_mark = min((self.n // self.stride + 1) * self.stride, self.total) \
                if self.n < self.total else math.inf
            self.pending = True

    def set_postfix(self, refresh: bool = False, **kw) -> None:
        self.postfix = kw
        if self.pending:
            self.pending = False
            print(self.line(), file=self.file, flush=True)

    def line(self) -> str:
        """``<desc>: step N/TOTAL (P%), S steps/s, last eval E, ETA H:MM:SS``."""
        try:
            rate = float(self.postfix.get("sps", "nan"))
        except ValueError:
            rate = math.nan
        eta = (self.total - self.n) / rate if rate > 0 else math.nan
        eta_text = "?" if not math.isfinite(eta) else \
            f"{int(eta) // 3600}:{int(eta) % 3600 // 60:02d}:{int(eta) % 60:02d}"
        return (f"{self.desc}: step {self.n:,}/{self.total:,} ({100 * self.n / max(self.total, 1):.0f}%), "
                f"{rate:,.0f} steps/s, last eval {self.postfix.get('eval', '-')}, ETA {eta_text}")

    def close(self) -> None:
        if self.pending:
            self.set_postfix(**self.postfix)
