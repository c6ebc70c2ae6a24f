"""The audit trail of Sec. III-D: bounded, exact, and readable."""
import json

import numpy as np
import pytest
import torch

import run
from runkeeper.audit import AUDIT_FILE, AuditLog, check_record, explain, read_audit
from hp_hr.prior import HeuristicPrior


def _fill(tmp_path, total=10_000, max_records=50):
    prior = HeuristicPrior((0.4, 0.3, 0.2, 0.1))
    log = AuditLog(tmp_path, total, prior, action_names=["left", "right", "stay"], predicate_names=["p", "q"],
                   alpha=[0.5, 0.5], gamma=0.99, lam=0.5, max_records=max_records)
    g = torch.Generator().manual_seed(0)
    for step in range(total):
        if log.decision_due(step):
            _, h_hat = prior(torch.randn(1, 3, 4, generator=g) * 3)
            log.decision(step, state_id=step * 7919, action=step % 3, logits=torch.randn(3, generator=g),
                         h_hat=h_hat[0], beta=0.6)
        if log.reward_due(step):
            psi_s, psi_n = np.array([0.2, 0.4]), np.array([0.6, 0.3])
            shaped = 1.0 + 0.5 * (0.99 * psi_n.mean() - psi_s.mean())
            log.reward(step, 1.0, shaped, psi_s, psi_n, terminated=False, names=["p", "q"])
    log.close()
    return read_audit(tmp_path)


def test_records_are_exact_and_bounded(tmp_path):
    header, records = _fill(tmp_path)
    decisions = [r for r in records if r["kind"] == "decision"]
    rewards = [r for r in records if r["kind"] == "reward"]
    assert header["components"] == ["sama", "dana", "bheda", "danda"]
    assert len(decisions) == 50 and len(rewards) == 50
    assert all(check_record(r) for r in decisions)
    for r in decisions:
        assert abs(np.log(r["p_prior"] / r["p_base"]) - r["log_odds"]) < 1e-9
    for r in rewards:
        assert abs(sum(r["increments"].values()) - (r["shaped"] - r["reward"])) < 1e-12


def test_explain_reads_a_partial_file_and_prints_named_components(tmp_path, capsys):
    _fill(tmp_path, total=1000, max_records=10)
    with open(tmp_path / AUDIT_FILE, "a") as fh:
        fh.write('{"kind": "decision", "st')          # a line still being written
    lines = explain(tmp_path, last=4)
    assert len(lines) == 4
    assert any("for:" in ln and "against:" in ln for ln in lines)
    assert any("paid by:" in ln for ln in lines)
    assert run.main(["--explain", str(tmp_path), "--step", "500"]) == 0
    out = capsys.readouterr().out
    assert "step       500" in out and "action 2 (stay)" in out
    json.loads((tmp_path / AUDIT_FILE).read_text().splitlines()[0])


def test_a_greedy_decision_is_explained_by_its_margin_over_the_runner_up(tmp_path):
    """Alg. 1 l.6 (DQN's argmax branch): Q(a) + beta HP(a) - [Q(b) + beta HP(b)] splits exactly into
    the Q margin and the named prior contributions; the record says when the prior changed the choice."""
    prior = HeuristicPrior((0.4, 0.3, 0.2, 0.1))
    log = AuditLog(tmp_path, 10, prior, action_names=["left", "right", "stay"], max_records=10)
    q = np.array([1.0, 0.9, -2.0])
    h_hat = np.array([[-1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.5, 0.0], [1.0, 1.0, 1.0, 1.0]])
    beta = 0.5
    score = q + beta * h_hat @ prior.w
    chosen = int(np.argmax(score))
    assert chosen == 1 and int(np.argmax(q)) == 0                  # the prior flips this decision
    log.greedy_decision(0, 42, chosen, q, h_hat, beta)
    log.close()
    _, (rec,) = read_audit(tmp_path)
    assert rec["branch"] == "greedy" and rec["runner_up"] == 0 and rec["q_choice"] == 0
    assert rec["margin"] == pytest.approx(score[1] - score[0], abs=1e-12)
    assert rec["q_margin"] == pytest.approx(-0.1, abs=1e-12)
    assert rec["components"]["sama"] == pytest.approx(beta * 0.4 * 2.0, abs=1e-12)
    assert check_record(rec)
    line = explain(tmp_path)[0]
    assert "chose action 1 (right) [greedy: argmax Q + beta HP]" in line
    assert "over runner-up 0 (left)" in line and "the prior changed the choice: Q alone picks 0 (left)" in line


def _hook(action_space, seed=0):
    from types import SimpleNamespace

    from gymnasium import spaces

    from hp_hr.hooks import PriorHook
    args = SimpleNamespace(weights_v=(0.25, 0.25, 0.25, 0.25), eta=1.0, kappa=0.5, seed=seed, unseen="zero",
                           fast_prior=False)
    return PriorHook(args, spaces.Box(-1.0, 1.0, (3,), np.float32), action_space, memory_size=2 ** 12)


@pytest.mark.parametrize("continuous", [False, True])
def test_a_decision_records_the_visit_count_of_the_slot_it_chose(continuous):
    """``count`` is the memory's count of the chosen (s, a): 0 before any visit, then one per
    transition absorbed for that action, and the other actions' slots stay at 0."""
    from gymnasium import spaces

    from runkeeper.audit import Audit
    hook = _hook(spaces.Box(-1.0, 1.0, (1,), np.float32) if continuous else spaces.Discrete(3))
    audit = Audit.__new__(Audit)              # only _count is exercised: it reads the hook alone
    audit.hook = hook
    obs = np.array([[0.3, -0.2, 0.9]], dtype=np.float32)
    cand = np.array([[[-0.9], [0.0], [0.9]]]) if continuous else None
    hook.scores(obs, None, None, np.zeros(1), candidates=cand)
    assert [audit._count(obs, a) for a in range(3)] == [0, 0, 0]
    chosen = cand[:, 2] if continuous else np.array([2])
    for _ in range(3):
        hook.observe(obs, chosen, np.ones(1), np.ones(1), np.zeros(1), np.zeros(1), np.zeros(1))
    hook.scores(obs, None, None, np.zeros(1), candidates=cand)
    assert [audit._count(obs, a) for a in range(3)] == [0, 0, 3]


def test_explain_says_what_the_memory_knew_of_the_chosen_slot(tmp_path):
    from runkeeper.audit import explain_record
    header, records = _fill(tmp_path, total=200, max_records=4)
    rec = next(r for r in records if r["kind"] == "decision")
    before = explain_record(rec, header)                              # a record written before the field
    never, twelve = (explain_record({**rec, "count": n}, header) for n in (0, 12))
    assert twelve.startswith(before) and twelve[len(before):].split()[-2] == "12"
    assert never.startswith(before) and never != before and not any(c.isdigit() for c in never[len(before):])
