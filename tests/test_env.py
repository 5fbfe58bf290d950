"""The learning environments (trailerflock.env): PettingZoo's and Gymnasium's own API checks, and
the episode against `tf.run`: no action / a zero residual is the run bit for bit (delay, jitter,
loss, bursts, an imperfect plant), an observation is the view the robot's agent had in that
run, a constant residual is the run with a law that adds it (`lbcs-residual`), a policy as a
residual law (`PolicyLaw`) is the environment's episode of that policy."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("pettingzoo")

import trailerflock as tf  # noqa: E402
from trailerflock.agents.controllers import ControllerSpec, LbCSResidual  # noqa: E402
from trailerflock.env import FlockEnv, FlockParallelEnv, PolicyLaw, encode  # noqa: E402
from trailerflock.env.observation import layout  # noqa: E402
from trailerflock.env.reward import Reward, formation_error  # noqa: E402
from trailerflock.experiment import inprocess  # noqa: E402
from trailerflock.experiment.api import with_laws  # noqa: E402

BURST = {"to_bad": 0.05, "to_good": 0.4}


def lossy(name: str, model: str, seed: int = 3, t_max: float = 12.0):
    """`name` with delay 0.2 s, jitter, drop, bursts and the mild plant."""
    return (tf.load(name)
            .with_comm(delay=0.2, jitter=0.1, drop=0.1, burst=BURST, peer_model=model, seed=seed)
            .with_plant_file("mild").with_time(t_max=t_max))  # fmt: skip


def same_arrays(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def play(env: FlockParallelEnv, policy, seed=None) -> tuple[list, dict]:
    """Run one episode; (every step's observations, the last infos)."""
    obs, infos = env.reset(seed=seed)
    seen = [obs]
    while env.agents:
        obs, _, _, _, infos = env.step({a: policy(a, obs[a]) for a in env.agents})
        seen.append(obs)
    return seen, infos


def zero(agent, obs):
    return np.zeros(3)


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(FlockParallelEnv(tf.load("line").with_time(t_max=3)), num_cycles=50)
    parallel_api_test(FlockParallelEnv(lossy("arrowhead", "hold", t_max=3), action="sigma",
                                       robots=["A2", "A5"]), num_cycles=50)  # fmt: skip


def test_gymnasium_check_env():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded observations, unnormalized actions: by design
        check_env(FlockEnv(tf.load("line").with_time(t_max=3)), skip_render_check=True)
        check_env(FlockEnv(lossy("arrowhead", "compensate", t_max=3), robot="A3"),
                  skip_render_check=True)  # fmt: skip


@pytest.mark.parametrize("model", ["predict", "hold", "compensate", "inflate", "extrapolate"])
def test_zero_residual_is_the_run(model):
    sc = lossy("arrowhead", model)
    env = FlockParallelEnv(sc)
    _, infos = play(env, zero)
    ref = inprocess.run(sc)
    assert same_arrays(env.episode.arrays(), ref.arrays)
    assert infos["A1"]["outcome"] == ref.ending.outcome
    assert infos["A1"]["tick"] == ref.ending.tick


def test_zero_residual_is_tf_run(tmp_path):
    sc = lossy("line", "predict", seed=5, t_max=8)
    env = FlockParallelEnv(sc)
    play(env, zero)
    res = tf.run(sc, out=tmp_path / "r", record=False)
    assert same_arrays(env.episode.arrays(), dict(np.load(tmp_path / "r" / "trajectory.npz")))
    assert res.outcome == env.episode.ending.outcome


@dataclass
class Spy:
    """A residual law that adds nothing and keeps every Knowledge it was given."""

    seen: list = field(default_factory=list)

    def residual(self, kn):
        self.seen.append(encode(kn))
        return np.zeros(3)


@pytest.mark.parametrize("model", ["hold", "compensate"])
def test_observation_is_the_agents_view_in_the_run(model):
    sc = lossy("arrowhead", model, seed=11, t_max=6)
    spy = Spy()
    inprocess.run(sc, controllers={3: spy})
    env = FlockParallelEnv(sc, robots=["A4"])
    seen, _ = play(env, zero)
    assert len(spy.seen) == len(seen) - 1  # the last observation is after the ending
    for k, (mine, theirs) in enumerate(zip(seen, spy.seen, strict=False)):
        assert np.array_equal(mine["A4"], theirs), f"tick {k}"
    ages = np.array([o["A4"][layout(6, 2)["ages"]] for o in seen[:-1]])
    assert ages.max() >= 2 and (ages[:, 3] == 0).all()  # stale peers; its own row is current


@pytest.mark.parametrize("model", ["predict", "hold", "compensate"])
def test_constant_residual_is_the_residual_law(model):
    sc = lossy("arrowhead", model, seed=2, t_max=8)
    r = np.array([0.05, -0.02, 0.01])
    env = FlockParallelEnv(sc, robots=["A3"])
    play(env, lambda a, o: r)
    ref = inprocess.run(sc, controllers={2: LbCSResidual(tuple(r))})
    assert same_arrays(env.episode.arrays(), ref.arrays)
    plain = inprocess.run(sc)
    assert not np.array_equal(plain.arrays["state"], ref.arrays["state"])
    # as a scenario's law by name, as every process can rebuild it
    named = sc.with_controllers({"A3": ControllerSpec("lbcs-residual", {"r": r.tolist()})})
    assert same_arrays(inprocess.run(named).arrays, ref.arrays)


def test_constant_sigma_is_a_sampled_law_under_hold():
    @dataclass
    class Const:
        s: tuple = (0.1, 0.0, 0.0)

        def sigma(self, kn):
            return np.array(self.s)

    sc = lossy("line", "hold", seed=4, t_max=6)
    env = FlockParallelEnv(sc, robots=["A2"], action="sigma")
    play(env, lambda a, o: np.array([0.1, 0.0, 0.0]))
    ref = inprocess.run(sc, controllers={1: Const()})
    assert same_arrays(env.episode.arrays(), ref.arrays)


def test_policy_law_is_the_episode_of_the_policy():
    sc = lossy("arrowhead", "compensate", seed=7, t_max=8)
    w = np.random.default_rng(0).normal(size=(3, 36)) * 1e-3

    def policy(obs):
        return w @ obs[:36]

    env = FlockParallelEnv(sc, robots=["A2"])
    play(env, lambda a, o: policy(o))
    ref = inprocess.run(sc, controllers={1: PolicyLaw(policy)})
    assert same_arrays(env.episode.arrays(), ref.arrays)


def test_seeds():
    sc = lossy("line", "hold", t_max=5)
    env = FlockParallelEnv(sc, robots=["A2"])
    a, _ = play(env, zero, seed=1)
    b, _ = play(env, zero, seed=2)
    c, _ = play(env, zero, seed=1)
    first = [o["A2"] for o in a]
    assert all(np.array_equal(x, y["A2"]) for x, y in zip(first, c, strict=True))
    assert any(not np.array_equal(x, y["A2"]) for x, y in zip(first, b, strict=False))
    # a seed is the scenario's comm and plant seed: the episode is tf.run of that scenario
    play(env, zero, seed=9)
    assert same_arrays(env.episode.arrays(), inprocess.run(env.setup.scenario_of(9)).arrays)
    # reset() without a seed continues the last seed's sequence, reproducibly
    env.reset(seed=3)
    d = [env.reset()[0]["A2"] for _ in range(2)]
    env.reset(seed=3)
    e = [env.reset()[0]["A2"] for _ in range(2)]
    assert all(np.array_equal(x, y) for x, y in zip(d, e, strict=True))


def test_contact_ends_the_episode_named():
    data = tf.load("line").to_dict()
    data["obstacles"].append({"x": 12.5, "y": 13.0, "radius": 0.6})
    env = FlockParallelEnv(tf.from_dict(data).with_time(t_max=20), robots=["A1", "A2"],
                           action="sigma")  # fmt: skip
    env.reset()
    steps = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step({"A1": [3.0, 0, 0], "A2": [0, 0, 0]})
        steps += 1
    assert infos["A1"]["outcome"] == "contact" and term == {"A1": True, "A2": True}
    assert not any(trunc.values())
    v = infos["A2"]["violation"]
    assert v["kind"] == "contact" and v["robots"] == ["A1"] and v["obstacle"] == 3
    assert rew["A1"] < -5 and steps == infos["A1"]["tick"]


def test_t_max_truncates():
    env = FlockEnv(tf.load("line").with_time(t_max=1), robot="A2")
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, info = env.step(np.zeros(3))
        done = term or trunc
    assert trunc and not term and info["outcome"] == "t_max" and info["tick"] == 10


def test_default_reward_and_a_callable():
    sc = tf.load("line").with_time(t_max=2)
    env = FlockParallelEnv(sc, robots=["A2"])
    obs, _ = env.reset()
    _, rew, _, _, _ = env.step({"A2": np.zeros(3)})
    ep = env.episode
    p = ep.params
    e0 = formation_error(sc.start_state(), p)[1]
    e1 = formation_error(ep.row.state, p)[1]
    assert rew["A2"] == pytest.approx(e0 - e1, abs=1e-15)  # far from every barrier
    got = []

    def mine(data):
        got.append(data)
        return {"A2": float(data.tick)}

    env = FlockParallelEnv(sc, robots=["A2"], reward=mine)
    env.reset()
    env.step({"A2": np.zeros(3)})
    _, rew, _, _, _ = env.step({"A2": np.zeros(3)})
    assert rew == {"A2": 1.0} and got[1].tick == 1 and got[1].state.shape == (sc.n, 7)
    assert Reward().end_bonus("contact") == -10.0 and Reward().end_bonus("converged") == 10.0


def test_actions_are_clipped_to_the_referee_bounds():
    sc = tf.load("line").with_time(t_max=2)
    env = FlockParallelEnv(sc, robots=["A2"], action="sigma")
    assert np.array_equal(env.action_space("A2").high, np.array(sc.referee.rise))
    env.reset()
    env.step({"A2": [100.0, -100.0, 0.0]})
    assert np.array_equal(env.episode.book.log.sigma[-1][1], [3.0, -6.0, 0.0])


def test_bad_input_is_named():
    sc = tf.load("line")
    with pytest.raises(tf.OptionError, match="no robot 'A9'"):
        FlockParallelEnv(sc, robots=["A9"])
    with pytest.raises(tf.OptionError, match="action must be one of"):
        FlockParallelEnv(sc, action="torque")
    with pytest.raises(tf.OptionError, match="A2 learns"):
        FlockParallelEnv(sc, robots=["A2"], controllers={"A2": "apf"})
    env = FlockParallelEnv(sc, robots=["A2"])
    env.reset()
    with pytest.raises(tf.OptionError, match="action of A2: expected 3 numbers"):
        env.step({"A2": [1.0, 2.0]})
    with pytest.raises(tf.OptionError, match="not finite"):
        env.step({"A2": [np.nan, 0, 0]})


def test_others_run_their_laws():
    sc = lossy("line", "predict", t_max=4)
    env = FlockParallelEnv(sc, robots=["A2"], controllers={"*": "apf"})  # all but the learner
    play(env, zero)
    others = {r: "apf" for r in sc.ids if r != "A2"}
    ref = inprocess.run(with_laws(sc, others, False)[0])
    assert same_arrays(env.episode.arrays(), ref.arrays)
    assert not same_arrays(env.episode.arrays(), inprocess.run(sc).arrays)


def test_render_records_each_episode(tmp_path):
    from rerun.chunk import RrdReader

    env = FlockParallelEnv(tf.load("line").with_time(t_max=2), robots=["A1"],
                           render_mode="rerun", render_dir=tmp_path)  # fmt: skip
    for seed in (0, 1):
        play(env, zero, seed=seed)
    env.close()
    files = sorted(tmp_path.glob("episode-*.rrd"))
    assert [f.name for f in files] == ["episode-0000.rrd", "episode-0001.rrd"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ticks = set()
        for chunk in RrdReader(files[1]).stream():
            if not chunk.is_static and "tick" in chunk.timeline_names:
                ticks.update(chunk.to_record_batch().column("tick").to_pylist())
    assert ticks == set(range(21))


def test_render_never_overwrites_a_recording(tmp_path):
    (tmp_path / "episode-0000.rrd").write_bytes(b"another run's")
    env = FlockParallelEnv(tf.load("line").with_time(t_max=1), robots=["A1"],
                           render_mode="rerun", render_dir=tmp_path)  # fmt: skip
    play(env, zero, seed=0)
    path = env.render()
    env.close()
    assert Path(path).name == "episode-0001.rrd" and Path(path).stat().st_size > 1000
    assert (tmp_path / "episode-0000.rrd").read_bytes() == b"another run's"


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("model", ["hold", "compensate"])
def test_vector_env_is_k_single_envs(compiled, model):
    from trailerflock.env import FlockVectorEnv

    sc = lossy("line", model, t_max=3)
    K, T = 3, 70
    vec = FlockVectorEnv(sc, num_envs=K, robot="A2", compiled=compiled, threads=1 + compiled)
    assert vec.path == ("compiled" if compiled else "loop")
    obs, _ = vec.reset(seed=10)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.05, 0.05, size=(T, K, 3))
    seen, rewards, done = [obs], [], []
    for t in range(T):
        obs, r, te, tr, infos = vec.step(acts[t])
        seen.append(obs), rewards.append(r), done.append(te | tr)
    assert np.array(done).sum() >= K  # every env ended once (t_max 3 s)
    for e in range(K):  # env e: FlockEnv with seed 10 + e, reset without a seed after each end
        one = FlockEnv(sc, robot="A2")
        o, _ = one.reset(seed=10 + e)
        assert np.array_equal(o, seen[0][e])
        ended = False
        for t in range(T):
            if ended:
                o, r, ended = one.reset()[0], 0.0, False
            else:
                o, r, te, tr, _ = one.step(acts[t, e])
                ended = te or tr
            assert np.array_equal(o, seen[t + 1][e]) and r == rewards[t][e], (e, t)
            assert ended == done[t][e]


def test_vector_env_several_learners_and_errors():
    from trailerflock.env import FlockVectorEnv

    vec = FlockVectorEnv(tf.load("line").with_time(t_max=1), num_envs=2, robots=["A2", "A3"],
                         compiled=False)  # fmt: skip
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 2, vec.setup.obs_size) and vec.action_space.shape == (2, 2, 3)
    _, r, _, _, _ = vec.step(np.zeros((2, 2, 3)))
    assert r.shape == (2,)
    with pytest.raises(tf.OptionError, match="environments \\[1\\]: not finite"):
        vec.step(np.array([np.zeros((2, 3)), np.full((2, 3), np.nan)]))
    with pytest.raises(tf.OptionError, match="num_envs"):
        FlockVectorEnv("line", num_envs=0)


def test_a_family_gives_a_scenario_per_episode():
    def family(seed):
        return tf.generate_one("discs", 0, seed, t_max=2.0)

    counts = [len(family(s).obstacles) for s in range(6)]
    with pytest.raises(tf.OptionError, match="max_obstacles"):
        for s in range(6):
            FlockParallelEnv(family, robots=["A2"]).reset(seed=s)
    env = FlockParallelEnv(family, robots=["A2"], max_obstacles=max(counts))
    part = layout(4, max(counts))
    for s in range(6):
        obs, _ = env.reset(seed=s)
        sc = family(s)
        discs = obs["A2"][part["obstacles"]].reshape(-1, 3)
        assert np.array_equal(discs[: counts[s]], sc.flock_params().obstacles)
        assert (discs[counts[s] :] == 0).all()
        play(env, zero, seed=s)
        assert same_arrays(env.episode.arrays(), inprocess.run(sc).arrays)
    assert len(set(counts)) > 1  # the family's disc count varies


def test_gymnasium_make_and_its_render_check(tmp_path):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import trailerflock.env.single  # noqa: F401 - registers trailerflock/Flock-v0

    env = gym.make("trailerflock/Flock-v0", scenario=tf.load("line").with_time(t_max=2),
                   robot="A3", render_mode="rerun", render_dir=tmp_path)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)  # with its render check: render() gives the recording's path
    assert env.unwrapped.render().endswith(".rrd") and list(tmp_path.glob("episode-*.rrd"))


@pytest.mark.parametrize("action", ["residual", "sigma"])
def test_compiled_vector_env_is_the_loop_with_endings_and_a_reward_callable(action):
    from trailerflock.env import FlockVectorEnv

    sc = lossy("line", "predict", seed=1, t_max=4)
    K, T = 4, 90
    rng = np.random.default_rng(3)
    acts = rng.uniform(-0.01, 0.01, size=(T, K, 2, 3))
    if action == "sigma":
        acts[:, :, 0] = 0.0  # A1 coasts
    acts[:, ::2, 0] = [3.0, 0.0, 8.0]  # envs 0 and 2: A1 pushed out of its bounds (a failure)
    out = {}
    for compiled in (False, True):
        for reward in (None, lambda d: d.tick + d.error):
            vec = FlockVectorEnv(sc, num_envs=K, robots=["A1", "A3"], action=action,
                                 compiled=compiled, reward=reward)  # fmt: skip
            assert vec.path == ("compiled" if compiled else "loop")
            seen = [vec.reset(seed=0)]
            for t in range(T):
                seen.append(vec.step(acts[t]))
            out[compiled, reward is None] = seen
    for default in (True, False):
        loop, comp = out[False, default], out[True, default]
        for t, (a, b) in enumerate(zip(loop, comp, strict=True)):
            for x, y in zip(a, b, strict=True):
                if isinstance(x, dict):  # infos: arrays (of dicts, for violations)
                    assert x.keys() == y.keys(), t
                    for key in x:
                        assert repr(np.asarray(x[key]).tolist()) == repr(
                            np.asarray(y[key]).tolist()), (t, key)
                else:
                    assert np.array_equal(x, y), t
    outcomes = {o for step in out[True, True][1:] for o in step[4].get("outcome", [])
                if isinstance(o, str) and o}  # fmt: skip
    assert "constraint" in outcomes and "t_max" in outcomes


def test_vector_env_loops_where_the_batch_does_not_reach():
    from trailerflock.env import FlockVectorEnv

    noisy = tf.load("line").with_plant(pose_noise=[0.01] * 7).with_time(t_max=1)
    vec = FlockVectorEnv(noisy, num_envs=2, robot="A2")
    assert vec.path == "loop" and "pose noise" in vec.why_loop
    apf = FlockVectorEnv(tf.load("line").with_time(t_max=1), num_envs=2, robot="A2",
                         controllers={"A1": "apf"})  # fmt: skip
    assert apf.path == "loop" and apf.why_loop
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, vec.setup.obs_size)


def test_compiled_vector_env_over_a_family():
    from trailerflock.env import FlockVectorEnv

    def family(seed):
        return (tf.generate_one("discs", 0, seed, robots=5, t_max=3.0)
                .with_comm(delay=0.2, drop=0.1, seed=seed, peer_model="hold")
                .with_plant_file("mild"))  # fmt: skip

    q = 12  # room for the fields of the later episodes' seeds too
    runs = {}
    for compiled in (False, True):
        vec = FlockVectorEnv(family, num_envs=3, robot="A4", compiled=compiled,
                             max_obstacles=q)  # fmt: skip
        assert vec.path == ("compiled" if compiled else "loop")
        steps = [vec.reset(seed=[0, 4, 5])]
        for t in range(70):  # each env ends at t_max (tick 30) and starts a new field
            steps.append(vec.step(np.full((3, 3), 0.01 * (t % 3 - 1))))
        runs[compiled] = steps
    assert len({len(family(s).obstacles) for s in (0, 4, 5)}) > 1
    for a, b in zip(runs[False], runs[True], strict=True):
        assert np.array_equal(a[0], b[0])
        if len(a) == 5:
            assert all(np.array_equal(x, y) for x, y in zip(a[1:4], b[1:4], strict=True))
