"""examples/learn_under_delay.ipynb runs top to bottom (its quick run, TRAILERFLOCK_QUICK=1: the
same code on fewer fields), writes only into its working folder, and what it prints is what
independent computations give: the training screen, the random search's candidates and the
choice of the best, the held-out outcomes of LbCS (every one) and of the tuned residual, the
failure counts and their Wilson intervals, the margins by their rule and LbCS's recomputed,
and the verdicts."""

from __future__ import annotations

import importlib.util
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("gymnasium")
pytest.importorskip("pettingzoo")

from helpers import cell_problems, execute_notebook, stream_text  # noqa: E402

import trailerflock as tf  # noqa: E402
from trailerflock.env import FlockVectorEnv  # noqa: E402
from trailerflock.env.reward import Reward  # noqa: E402
from trailerflock.experiment import inprocess  # noqa: E402
from trailerflock.experiment.study import wilson  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "examples" / "learn_under_delay.ipynb"
LAWS = ("lbcs", "residual", "apf")
FAILED = ("contact", "constraint", "not_finite", "prediction")
SCREEN, N_FAIL, N_PASS, N_CAND, HELD_OUT, N_APF = 8, 1, 1, 2, 6, 1  # the notebook's QUICK sizes


def make(seed: int, index: int, delay: float = 0.2):
    """The notebook's field: discs (6 robots, 18 per 1000 m2), `delay` under hold, mild, 600 s."""
    return (tf.generate_one("discs", seed=seed, index=index, robots=6, density=18.0)
            .with_comm(delay=delay, peer_model="hold").with_plant_file("mild")
            .with_time(t_max=600.0))  # fmt: skip


def failed(outcome: str) -> bool:
    return outcome in FAILED or outcome.startswith("controller_")


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    work = tmp_path_factory.mktemp("notebook")
    before = sorted(p.name for p in NOTEBOOK.parent.iterdir())
    os.environ["TRAILERFLOCK_QUICK"] = "1"  # the kernel inherits it
    try:
        nb = execute_notebook(NOTEBOOK, work, timeout=900)
    finally:
        del os.environ["TRAILERFLOCK_QUICK"]
    assert sorted(p.name for p in NOTEBOOK.parent.iterdir()) == before  # nothing in the repo
    out = "\n".join(stream_text(c) for c in nb.cells if c.cell_type == "code")
    return nb, work, out


def lines(out: str, tag: str) -> list[list[str]]:
    return [line.split()[1:] for line in out.splitlines() if line.startswith(tag + " ")]


def fields(words: list[str]) -> dict[str, str]:
    return dict(w.split("=", 1) for w in words if "=" in w)


def theta_of(out: str) -> tuple[float, ...]:
    (words,) = lines(out, "TUNED")
    return tuple(float(x) for x in fields(words)["theta"].split(","))


def results(out: str) -> dict[str, tuple[int, int, float, float, float]]:
    rows = {}
    for line in out.splitlines():
        m = re.fullmatch(r"RESULT (\w+)\s+(\d+)\s+(\d+)\s+([\d.]+) \[\s*([\d.]+),\s*([\d.]+)\]",
                         line)  # fmt: skip
        if m:
            rows[m[1]] = (int(m[2]), int(m[3]), float(m[4]), float(m[5]), float(m[6]))
    return rows


def held_out(out: str) -> dict[str, dict[str, str]]:
    return {words[0]: fields(words[1:]) for words in lines(out, "HELDOUT")}


def test_every_cell_ran(executed):
    nb, work, out = executed
    problems = cell_problems(nb)
    assert not problems, problems
    assert (work / "learn_under_delay.png").stat().st_size > 10_000
    assert (work / "residual_policy.py").exists()
    (same,) = lines(out, "SAME")
    assert same[-1] == "True" and same[1] == same[2]  # the env episode is the PolicyLaw run
    (vector,) = lines(out, "VECTOR")
    assert fields(vector)["path"] == "compiled"
    assert fields(vector)["envs"] == str(N_CAND * (N_FAIL + N_PASS))


def test_the_screen_and_the_search_are_what_they_say(executed):
    _, _, out = executed
    screen = [inprocess.run(make(0, i)).summary["outcome"] for i in range(SCREEN)]
    fails = [i for i, o in enumerate(screen) if failed(o)]
    passes = [i for i, o in enumerate(screen) if not failed(o)]
    (words,) = lines(out, "SCREEN")
    assert words == [f"failures={len(fails)}/{SCREEN}", "indices=" + ",".join(map(str, fails))]
    train = fails[:N_FAIL] + passes[:N_PASS]
    (words,) = lines(out, "TRAIN")
    assert words == [",".join(f"discs-s0-{i:04d}:{screen[i]}" for i in train)]
    rng = np.random.default_rng(0)
    want = [(0.0, 1.0, 0.0)] + [(rng.uniform(0, 3), rng.uniform(0.2, 2.0), rng.uniform(-3, 3))
                                for _ in range(N_CAND - 1)]  # fmt: skip
    cands = [fields(w) for w in lines(out, "CANDIDATE")]
    assert [tuple(float(x) for x in c["theta"].split(",")) for c in cands] == want
    # the zero residual is LbCS: it fails on the training fields that LbCS fails on
    assert cands[0]["train_failures"] == f"{len(fails[:N_FAIL])}/{len(train)}"
    objective = [float(c["objective"]) for c in cands]
    assert theta_of(out) == want[int(np.argmax(objective))]


def test_the_table_is_what_independent_runs_give(executed):
    _, work, out = executed
    rows, seen = results(out), held_out(out)
    assert set(rows) == set(LAWS) and len(seen) == HELD_OUT
    for law, (k, n, rate, lo, hi) in rows.items():
        marked = [s[law] for s in seen.values() if s[law] != "-"]
        assert n == (N_APF if law == "apf" else HELD_OUT)
        assert k == sum(failed(o) for o in marked[:n])
        w = wilson(k, n)
        assert (rate, lo, hi) == (round(100 * k / n, 1), round(100 * w[0], 1),
                                  round(100 * w[1], 1))  # fmt: skip
    for i in range(HELD_OUT):  # every LbCS row, recomputed
        name = f"discs-s1-{i:04d}"
        assert inprocess.run(make(1, i)).summary["outcome"] == seen[name]["lbcs"], name
    # the tuned residual on the first held-out field, in a vector environment of its own
    spec = importlib.util.spec_from_file_location("policy", work / "residual_policy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sc = make(1, 0)
    env = FlockVectorEnv(lambda s: make(1, 0), num_envs=1, robots=sc.ids, max_obstacles=16,
                         reward=Reward(failure=-1000.0))  # fmt: skip
    policy = mod.Residual(theta_of(out), sc.n, 16)
    obs, _ = env.reset(seed=0)
    while True:
        obs, _, term, trunc, info = env.step(policy(obs.reshape(sc.n, -1)).reshape(1, sc.n, 3))
        if term[0] or trunc[0]:
            break
    assert info["outcome"][0] == seen["discs-s1-0000"]["residual"]


def test_the_margins(executed):
    _, _, out = executed
    margins = {w[0]: w for w in lines(out, "MARGIN")}
    assert set(margins) == set(LAWS)
    for law, words in margins.items():
        pairs = [w.split(":", 1) for w in words[2:-1]]
        delays, outs = [int(d) for d, _ in pairs], [o for _, o in pairs]
        ok = next((j for j, o in enumerate(outs) if failed(o)), len(outs))
        want = "none" if ok == 0 else (f">={delays[-1]}" if ok == len(outs) else
                                       str(delays[ok - 1]))  # fmt: skip
        assert words[-1] == "margin=" + want, law
    words = margins["lbcs"]
    index = int(words[1].rsplit("-", 1)[1])
    for w in words[2:-1]:
        d, got = w.split(":", 1)
        assert inprocess.run(make(1, index, round(0.1 * int(d), 1))).summary["outcome"] == got


def test_the_verdicts_are_the_intervals_and_the_paired_counts(executed):
    _, _, out = executed
    rows, seen = results(out), held_out(out)
    verdicts = {w[0]: w for w in lines(out, "VERDICT")}
    assert len(verdicts) == 3
    for pair, words in verdicts.items():
        a, b = pair.split("-vs-")
        (_, _, _, la, ha), (_, _, _, lb, hb) = rows[a], rows[b]
        assert words[1] == ("overlap" if la <= hb and lb <= ha else "separate"), pair
        both = [s for s in seen.values() if s[a] != "-" and s[b] != "-"][: rows["apf"][1]
                                                                         if "apf" in pair
                                                                         else None]
        only_a = sum(failed(s[a]) and not failed(s[b]) for s in both)
        only_b = sum(failed(s[b]) and not failed(s[a]) for s in both)
        f = fields(words)
        assert (int(f["paired"]), int(f[f"only_{a}"]), int(f[f"only_{b}"])) == (
            len(both), only_a, only_b)
        m = only_a + only_b  # the exact two-sided sign test, by its definition
        tail = sum(math.comb(m, j) for j in range(min(only_a, only_b) + 1)) / 2**m
        assert float(f["sign_p"]) == pytest.approx(min(1.0, 2 * tail), abs=5e-5)
